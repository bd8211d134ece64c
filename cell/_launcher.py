"""The composition root: starts each service as its own process and hands it its capabilities.

The launcher follows the authority table and nothing else. Each service gets one Unix socket in
a run directory only the owner can open; over it the service receives exactly its row's grants,
each wrapped in a revocable membrane, and exports what it serves. When a service dies, every
wrapper it held and every wrapper of what it served is cut, the crash is recorded in the ledger,
and it is restarted with backoff and fresh grants.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import json
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import capnp

from cell import _schema as schema
from cell._alarmcaps import SupervisorEventsClient
from cell._authority import AUDIT, AUTHORITY, ServiceSpec, start_order
from cell._caps import AuditWriterClient
from cell._config import Settings, default_mockplc_control
from cell._membrane import Revoker, revocable
from cell._types import AuditEntryDraft

log = logging.getLogger("cell.launcher")

READY_TIMEOUT_S = 30.0
STOP_GRACE_S = 3.0
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 30.0
# A service that stayed up this long is considered healthy again; its backoff starts over.
BACKOFF_RESET_AFTER_S = 60.0
# How long the "service restarted" alarm condition stays in force after the service is back.
RESTART_EVENT_HOLD_S = 10.0
# How often the launcher has the ledger verified (also once at start).
LEDGER_VERIFY_PERIOD_S = 600.0
ALARMS = "alarms"
EVENT_SERVICE_RESTARTED = "supervisor.service_restarted"
EVENT_LEDGER_VERIFY_FAILED = "supervisor.ledger_verify_failed"


class LaunchError(Exception):
    """The cell could not be brought up; the message says which part and why."""


def _die_with_parent() -> None:
    # Linux: the child gets SIGKILL when the launcher dies, even by SIGKILL, so nothing is left.
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL)


@dataclass
class _Wrapper:
    revoker: Revoker
    issuer: str
    holder: str
    capability: str


@dataclass
class _Instance:
    spec: ServiceSpec
    generation: int
    process: asyncio.subprocess.Process | None = None
    server: asyncio.AbstractServer | None = None
    exports: dict[str, Any] = field(default_factory=dict)
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    revoked_names: list[str] = field(default_factory=list)
    revoked_changed: asyncio.Condition = field(default_factory=asyncio.Condition)
    connected: bool = False
    started_at: float = 0.0


class _Host(schema.host.ServiceHost.Server):  # type: ignore[misc]
    """The launcher's side of one service connection."""

    def __init__(self, launcher: Launcher, instance: _Instance) -> None:
        self._launcher = launcher
        self._instance = instance

    async def grants(self, _context: Any, **_: Any) -> None:
        """Hand over the row's capabilities, each freshly wrapped; a late grant whose issuer is
        not up yet goes over as revoked, so its holder asks again once the issuer is up."""
        caps = _context.results.init("caps")
        spec = self._instance.spec
        for grant in spec.holds:
            if grant.late and not self._launcher._up[grant.issuer].is_set():
                wrapped = self._launcher._not_yet(spec.name, grant.capability, grant.issuer)
            else:
                wrapped = await self._launcher._wrap_grant(spec.name, grant.capability)
            setattr(caps, grant.capability, wrapped)

    async def regrant(self, name: str, _context: Any, **_: Any) -> None:
        """A fresh wrapper for one granted capability, once its issuer is back."""
        held = {g.capability for g in self._instance.spec.holds}
        if name not in held:
            raise PermissionError(f"{self._instance.spec.name} holds no {name!r}")
        wrapped = await self._launcher._wrap_grant(self._instance.spec.name, str(name), wait=True)
        setattr(_context.results.init("caps"), str(name), wrapped)

    async def export(self, caps: Any, **_: Any) -> None:
        """Take the capabilities the service serves; anything outside its row is refused."""
        spec = self._instance.spec
        offered = {f for f in schema.CAPABILITY_INTERFACES if caps._has(f)}
        extra = offered - set(spec.serves)
        if extra:
            raise PermissionError(f"{spec.name} may not serve {sorted(extra)}")
        for name in offered:
            self._instance.exports[name] = getattr(caps, name)

    async def ready(self, **_: Any) -> None:
        """The service is up."""
        self._instance.ready.set()

    async def revocations(self, seen: int, _context: Any, **_: Any) -> None:
        """Wait until more of this service's grants are revoked than it has seen."""
        instance = self._instance
        async with instance.revoked_changed:
            await instance.revoked_changed.wait_for(lambda: len(instance.revoked_names) > seen)
            names = list(instance.revoked_names)
        _context.results.count = len(names)
        _context.results.names = names


class Launcher:
    """Starts, wires, watches and stops the services of one cell."""

    def __init__(
        self,
        settings: Settings,
        *,
        table: tuple[ServiceSpec, ...] = AUTHORITY,
        python: str = sys.executable,
        start_mock_plc: bool | None = None,
        backoff_first_s: float = BACKOFF_FIRST_S,
        backoff_max_s: float = BACKOFF_MAX_S,
    ) -> None:
        self._settings = settings
        self._table = table
        self._python = python
        self._start_mock = settings.sim if start_mock_plc is None else start_mock_plc
        self._backoff_first_s = backoff_first_s
        self._backoff_max_s = backoff_max_s
        self._instances: dict[str, _Instance] = {}
        self._up: dict[str, asyncio.Event] = {spec.name: asyncio.Event() for spec in table}
        self._wrappers: list[_Wrapper] = []
        self._restarts: dict[str, int] = {spec.name: 0 for spec in table}
        self._run_dir = Path()
        self._settings_path = Path()
        self._mock: asyncio.subprocess.Process | None = None
        self._stopping = False
        self._tasks: set[asyncio.Task[Any]] = set()
        self._launcher_audit: AuditWriterClient | None = None
        self._pending_audit: list[AuditEntryDraft] = []
        self._audit_lock = asyncio.Lock()
        self._log_files: dict[str, Any] = {}
        # Processes spawned ahead of their turn at start-up, waiting for their socket.
        self._prestarted: dict[str, asyncio.subprocess.Process] = {}
        # Supervisor events in force, for the alarm service: restarting services, verify failures.
        self._restarting: set[str] = set()
        self._ledger_failed = False
        self.ready_after_s = 0.0

    # ----------------------------------------------------------------- lifecycle

    async def __aenter__(self) -> Launcher:
        started = time.monotonic()
        self._note_unclean_stop()
        self._settings.log_dir.mkdir(parents=True, exist_ok=True)
        self._run_dir = Path(
            tempfile.mkdtemp(prefix="cell-run-", dir=os.environ.get("XDG_RUNTIME_DIR"))
        )
        os.chmod(self._run_dir, 0o700)
        self._settings_path = self._run_dir / "settings.json"
        fd = os.open(self._settings_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as out:
            out.write(self._settings.to_json())
        order = list(start_order() if self._table is AUTHORITY else self._table)
        try:
            # Every service's process is spawned at once, so each loads its code while those
            # before it start; it connects only once its socket exists (see `_start`).
            for spec in order:
                await self._prestart(spec)
            if self._start_mock:
                await self._start_mock_plc()
            for spec in order:
                await self._start(spec)
        except BaseException:
            await self.aclose()
            raise
        self.ready_after_s = time.monotonic() - started
        self._write_run_file()
        if any(spec.name == AUDIT for spec in self._table):
            self._spawn(self._verify_ledger_forever())
        log.info("cell ready", extra={"ready_after_s": round(self.ready_after_s, 3)})
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Stop every service (holders first, the ledger last) and the mock PLC. Idempotent."""
        if self._stopping:
            return
        self._stopping = True
        for task in list(self._tasks):
            task.cancel()
        for spec in reversed(start_order()):
            instance = self._instances.get(spec.name)
            if instance is None:
                continue
            if spec.name == AUDIT:
                await self._record("launcher.stop", "ok", {"services": len(self._instances)})
            code = await self._terminate(instance)
            if spec.name != AUDIT:
                await self._record("service.stop", "ok", {"service": spec.name, "exit_code": code})
        for process in self._prestarted.values():
            await self._terminate_process(process)
        self._prestarted.clear()
        if self._mock is not None:
            await self._terminate_process(self._mock)
        for handle in self._log_files.values():
            handle.close()
        shutil.rmtree(self._run_dir, ignore_errors=True)
        with contextlib.suppress(FileNotFoundError):
            (self._settings.state_path / "run.json").unlink()

    def statistics(self) -> dict[str, object]:
        """What runs, with pids and restart counts, for diagnostics and tests."""
        return {
            "launcher_pid": os.getpid(),
            "run_dir": str(self._run_dir),
            "ready_after_s": self.ready_after_s,
            "mockplc_pid": self._mock.pid if self._mock else None,
            "services": {
                name: {
                    "pid": inst.process.pid if inst.process else None,
                    "generation": inst.generation,
                    "restarts": self._restarts[name],
                    "up": self._up[name].is_set(),
                }
                for name, inst in self._instances.items()
            },
        }

    async def wait_up(self, name: str, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the named service is (again) up."""
        await asyncio.wait_for(self._up[name].wait(), timeout_s)

    # ----------------------------------------------------------------- grants

    async def _wrap_grant(self, holder: str, capability: str, wait: bool = False) -> Any:
        spec = next(s for s in self._table if s.name == holder)
        grant = next(g for g in spec.holds if g.capability == capability)
        if wait:
            await self._up[grant.issuer].wait()
        issuer = self._instances.get(grant.issuer)
        if issuer is None or not issuer.ready.is_set():
            raise LookupError(f"{grant.issuer} is not up; {capability} cannot be granted yet")
        if capability == "auditWriter":
            target = (await issuer.exports["auditMinter"].writerFor(holder)).writer
        else:
            target = issuer.exports[capability]
        interface = schema.CAPABILITY_INTERFACES[capability]
        label = f"{capability} from {grant.issuer} to {holder}"
        wrapper, revoker = revocable(interface, target, label)
        self._wrappers.append(_Wrapper(revoker, grant.issuer, holder, capability))
        return wrapper

    def _not_yet(self, holder: str, capability: str, issuer: str) -> Any:
        """A wrapper that is revoked from the start: the issuer of a late grant is not up."""
        interface = schema.CAPABILITY_INTERFACES[capability]
        label = f"{capability} from {issuer} to {holder}"
        wrapper, revoker = revocable(interface, None, label)
        revoker.revoke(f"{issuer} is not up yet")
        return wrapper

    async def _revoke_for(self, name: str, reason: str) -> int:
        cut: list[_Wrapper] = []
        for wrapper in self._wrappers:
            if name in (wrapper.issuer, wrapper.holder) and not wrapper.revoker.revoked:
                wrapper.revoker.revoke(reason)
                cut.append(wrapper)
        self._wrappers = [w for w in self._wrappers if not w.revoker.revoked]
        # Tell the surviving holders now, so they fail closed at once, not at their next call.
        for wrapper in cut:
            holder = self._instances.get(wrapper.holder)
            if holder is not None and wrapper.holder != name:
                async with holder.revoked_changed:
                    holder.revoked_names.append(wrapper.capability)
                    holder.revoked_changed.notify_all()
        return len(cut)

    # ----------------------------------------------------------------- processes

    async def _start(self, spec: ServiceSpec) -> None:
        generation = (
            self._instances[spec.name].generation + 1 if spec.name in self._instances else 1
        )
        instance = _Instance(spec=spec, generation=generation)
        self._instances[spec.name] = instance
        socket_path = self._socket_path(spec)
        with contextlib.suppress(FileNotFoundError):
            socket_path.unlink()

        async def on_connect(stream: Any) -> None:
            if instance.connected:
                return  # one connection per service instance; anything else is refused
            instance.connected = True
            server = capnp.TwoPartyServer(stream, bootstrap=_Host(self, instance))
            await server.on_disconnect()

        instance.server = await capnp.AsyncIoStream.create_unix_server(on_connect, str(socket_path))
        os.chmod(socket_path, 0o600)
        prestarted = self._prestarted.pop(spec.name, None) if generation == 1 else None
        instance.process = prestarted or await self._spawn_service(spec)
        instance.started_at = time.monotonic()
        exited = asyncio.ensure_future(instance.process.wait())
        ready = asyncio.ensure_future(instance.ready.wait())
        done, _ = await asyncio.wait(
            {exited, ready}, timeout=READY_TIMEOUT_S, return_when="FIRST_COMPLETED"
        )
        if ready not in done:
            ready.cancel()
            code = instance.process.returncode
            exited.cancel()
            await self._terminate(instance)
            raise LaunchError(
                f"service {spec.name} did not become ready"
                + (f" (exited with code {code}; see its log)" if code is not None else "")
            )
        exited.cancel()
        self._up[spec.name].set()
        if spec.name == AUDIT:
            minted = await instance.exports["auditMinter"].writerFor("launcher")
            self._launcher_audit = AuditWriterClient(minted.writer)
            await self._flush_audit()
        if spec.name == ALARMS:
            await self._push_events()  # a restarted alarm service learns what is in force
        if generation > 1:
            self._spawn(self._end_restart_event(spec.name))
        action = "service.start" if generation == 1 else "service.restart"
        await self._record(
            action,
            "ok",
            {"service": spec.name, "pid": instance.process.pid, "generation": generation},
        )
        log.info(
            "service up",
            extra={
                "service_name": spec.name,
                "pid": instance.process.pid,
                "generation": generation,
            },
        )
        self._spawn(self._watch(instance))
        self._write_run_file()

    def _socket_path(self, spec: ServiceSpec) -> Path:
        return self._run_dir / f"{spec.name}.sock"

    async def _spawn_service(self, spec: ServiceSpec) -> asyncio.subprocess.Process:
        """Spawn a service's process; it connects to its socket as soon as that exists."""
        process = await asyncio.create_subprocess_exec(
            self._python,
            "-m",
            spec.module,
            "--host-socket",
            str(self._socket_path(spec)),
            "--settings",
            str(self._settings_path),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            preexec_fn=_die_with_parent,
        )
        self._spawn(self._pump_log(spec.name, process))
        return process

    async def _prestart(self, spec: ServiceSpec) -> None:
        self._prestarted[spec.name] = await self._spawn_service(spec)

    async def _watch(self, instance: _Instance) -> None:
        assert instance.process is not None
        code = await instance.process.wait()
        if self._stopping or self._instances.get(instance.spec.name) is not instance:
            return
        name = instance.spec.name
        self._up[name].clear()
        cut = await self._revoke_for(name, f"{name} exited with code {code}")
        if instance.server is not None:
            instance.server.close()
        log.error(
            "service died; its capabilities are revoked and it will be restarted",
            extra={"service_name": name, "exit_code": code, "revoked": cut},
        )
        await self._record(
            "service.crash", "crashed", {"service": name, "exit_code": code, "revoked": cut}
        )
        self._restarting.add(name)
        await self._push_events()
        if time.monotonic() - instance.started_at > BACKOFF_RESET_AFTER_S:
            self._restarts[name] = 0
        delay = min(self._backoff_first_s * 2 ** self._restarts[name], self._backoff_max_s)
        self._restarts[name] += 1
        while not self._stopping:
            await asyncio.sleep(delay)
            try:
                await self._start(instance.spec)
                return
            except LaunchError as err:
                log.error("restart failed: %s", err, extra={"service_name": name})
                delay = min(delay * 2, self._backoff_max_s)

    async def _terminate(self, instance: _Instance) -> int | None:
        self._up[instance.spec.name].clear()
        await self._revoke_for(instance.spec.name, f"{instance.spec.name} stopped")
        code = None
        if instance.process is not None:
            code = await self._terminate_process(instance.process)
        if instance.server is not None:
            instance.server.close()
        return code

    async def _terminate_process(self, process: asyncio.subprocess.Process) -> int:
        if process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                process.terminate()
            try:
                await asyncio.wait_for(process.wait(), STOP_GRACE_S)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    process.kill()
                await process.wait()
        return process.returncode if process.returncode is not None else -1

    async def _pump_log(self, name: str, process: asyncio.subprocess.Process) -> None:
        assert process.stderr is not None
        path = self._settings.log_dir / f"{name}.jsonl"
        handle = self._log_files.get(name)
        if handle is None:
            handle = self._log_files[name] = path.open("a", buffering=1)
        while line := await process.stderr.readline():
            text = line.decode(errors="replace").rstrip("\n")
            if not text.startswith("{"):
                # A crash traceback or a library print: keep it, as a JSON line.
                text = json.dumps({"service": name, "level": "error", "msg": text})
            handle.write(text + "\n")
            sys.stdout.write(text + "\n")
        sys.stdout.flush()

    async def _start_mock_plc(self) -> None:
        control = self._settings.mockplc_control or default_mockplc_control()
        if _port_open(self._settings.plc_host, self._settings.plc_port):
            raise LaunchError(
                f"cannot start the mock PLC: {self._settings.plc_host}:{self._settings.plc_port} "
                "is already in use (another cell running? use --plc-port)"
            )
        # The mock serves OPC UA only when the gateway uses it: asyncua costs ~0.7 s CPU to start.
        ports = [self._settings.plc_port]
        opcua_args: list[str] = []
        if self._settings.plc_protocol == "opcua":
            ports.append(self._settings.mockplc_opcua_port)
            opcua_args = ["--opcua-port", str(self._settings.mockplc_opcua_port)]
            opcua_args += _mock_opcua_security_args(self._settings)
        self._mock = await asyncio.create_subprocess_exec(
            self._python,
            "-m",
            "mockplc",
            "serve",
            "--address",
            self._settings.plc_host,
            "--port",
            str(self._settings.plc_port),
            *opcua_args,
            "--control",
            control,
            "--seed",
            str(self._settings.mockplc_seed),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            preexec_fn=_die_with_parent,
        )
        self._spawn(self._pump_log("mockplc", self._mock))
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            if self._mock.returncode is not None:
                raise LaunchError(
                    f"the mock PLC exited with code {self._mock.returncode} "
                    f"(is port {self._settings.plc_port} already in use?)"
                )
            if all(_port_open(self._settings.plc_host, port) for port in ports):
                return
            await asyncio.sleep(0.05)
        raise LaunchError(f"the mock PLC did not open its ports {ports} within 15 s")

    # ----------------------------------------------------------------- ledger

    async def _record(self, action: str, result: str, parameters: dict[str, object]) -> None:
        draft = AuditEntryDraft(action=action, result=result, parameters=parameters)
        self._pending_audit.append(draft)
        await self._flush_audit()

    async def _flush_audit(self) -> None:
        # Entries made while the ledger service is down wait here and go in once it is back.
        # One flush at a time, so two callers never append (or drop) the same entry.
        async with self._audit_lock:
            while self._pending_audit:
                if self._launcher_audit is None or not self._up[AUDIT].is_set():
                    return
                try:
                    await self._launcher_audit.append(self._pending_audit[0])
                except Exception as err:
                    log.warning(
                        "ledger not reachable; %d entries wait: %s", len(self._pending_audit), err
                    )
                    self._launcher_audit = None
                    return
                self._pending_audit.pop(0)

    # ----------------------------------------------------------------- supervisor events

    def _events(self) -> frozenset[str]:
        events = set()
        if self._restarting:
            events.add(EVENT_SERVICE_RESTARTED)
            # One more event per service, so the alarm can say which ones.
            events.update(f"{EVENT_SERVICE_RESTARTED}:{name}" for name in self._restarting)
        if self._ledger_failed:
            events.add(EVENT_LEDGER_VERIFY_FAILED)
        return frozenset(events)

    async def _push_events(self) -> None:
        # The alarm service turns these into alarms; while it is itself down they wait here and
        # are sent again when it is back.
        alarms = self._instances.get(ALARMS)
        if alarms is None or not self._up[ALARMS].is_set():
            return
        try:
            await SupervisorEventsClient(alarms.exports["supervisorEvents"]).set(self._events())
        except Exception as err:
            log.warning("could not tell the alarm service about supervisor events: %s", err)

    async def _end_restart_event(self, name: str) -> None:
        await asyncio.sleep(RESTART_EVENT_HOLD_S)
        instance = self._instances.get(name)
        if instance is not None and self._up[name].is_set():
            self._restarting.discard(name)
            await self._push_events()

    async def _verify_ledger_forever(self) -> None:
        while not self._stopping:
            audit = self._instances.get(AUDIT)
            if audit is not None and self._up[AUDIT].is_set():
                try:
                    report = (await audit.exports["auditReader"].verify()).report
                except Exception as err:
                    log.warning("ledger verification could not run: %s", err)
                else:
                    ok, reason = bool(report.ok), str(report.reason)
                    await self._record(
                        "ledger.verify",
                        "ok" if ok else "failed",
                        {"entries": int(report.entries), "reason": reason},
                    )
                    if not ok and not self._ledger_failed:
                        log.error("the audit ledger failed verification: %s", reason)
                        self._ledger_failed = True
                        await self._push_events()
            await asyncio.sleep(LEDGER_VERIFY_PERIOD_S)

    # ----------------------------------------------------------------- helpers

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _note_unclean_stop(self) -> None:
        """A run file left behind means the last launcher never stopped cleanly (SIGKILL, a
        power cut): say so in the ledger at this start, with what the file knew."""
        path = self._settings.state_path / "run.json"
        try:
            previous = json.loads(path.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as err:
            previous = {"unreadable": str(err)}
        # A second cell on the same state folder is refused elsewhere (its ports, the job
        # store's lock); a pid here may belong to anything by now, so it proves nothing.
        pid = previous.get("launcher_pid") if isinstance(previous, dict) else None
        written_at = path.stat().st_mtime if path.exists() else 0.0
        log.warning(
            "the last run did not stop cleanly (launcher pid %s); recorded in the ledger", pid
        )
        services = previous.get("services", {}) if isinstance(previous, dict) else {}
        self._pending_audit.append(
            AuditEntryDraft(
                action="launcher.unclean_stop",
                result="recorded",
                parameters={
                    "previous_launcher_pid": pid,
                    "run_file_written_at": round(written_at, 3),
                    "services": sorted(services) if isinstance(services, dict) else [],
                },
            )
        )

    def _write_run_file(self) -> None:
        path = self._settings.state_path / "run.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.statistics(), indent=2))
        tmp.replace(path)


def _port_open(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((host, port)) == 0


async def run_until_signalled(settings: Settings) -> int:
    """`cell run`: bring the cell up, print where it is, and run until SIGINT/SIGTERM."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    try:
        async with Launcher(settings) as launcher:
            print(
                f"cell ready in {launcher.ready_after_s:.1f} s: console http://{settings.web_host}:"
                f"{settings.web_port}/  (not a safety function; Ctrl-C stops everything)",
                file=sys.stderr,
                flush=True,
            )
            await stop.wait()
            print("stopping the cell ...", file=sys.stderr, flush=True)
    except LaunchError as err:
        print(f"cell run: {err}", file=sys.stderr)
        return 1
    return 0


def run_cell(settings: Settings) -> int:
    """Run the cell in this process until signalled; returns the exit status."""
    return int(asyncio.run(capnp.run(run_until_signalled(settings))))


def _mock_opcua_security_args(settings: Settings) -> list[str]:
    """`[mockplc] opcua_security` as the mock's flags: its own pki folder under the state dir.

    The mock trusts the first client certificate it meets (the gateway's; sim only) and, when
    `[plc] opcua_user_file` is set, that user. Only paths travel in argv, never a secret.
    """
    if settings.mockplc_opcua_security != "sign_and_encrypt":
        return []
    pki = settings.state_path / "mockplc" / "opcua-pki"
    args = ["--opcua-security", "sign_and_encrypt", "--opcua-pki", str(pki)]
    args.append("--opcua-trust-on-first-use")
    if settings.plc_opcua_user_file:
        args += ["--opcua-user-file", settings.plc_opcua_user_file]
    return args
