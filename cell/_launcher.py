"""The composition root: starts each service as its own process and hands it its capabilities.

The launcher follows the authority table and nothing else. Each service gets one Unix socket in
a run directory only the owner can open; over it the service receives exactly its row's grants,
each wrapped in a revocable membrane, and exports what it serves. When a service dies, every
wrapper it held and every wrapper of what it served is cut, the crash is recorded in the ledger,
and it is restarted with backoff and fresh grants.

This module runs the processes (spawn, watch, restart with backoff, terminate, log pump). The
connection each service talks to is `cell._launcher_host`, the wrapping and cutting of grants
`cell._launcher_grants`, the launcher's own ledger entries `cell._launcher_ledger`, the events
it raises for the alarm service `cell._launcher_events`, the mock PLC's command line
`cell._launcher_mockplc`, the log pumps `cell._logpump`, the run file `cell._launcher_runfile`,
the drill bench it serves itself in `--sim` `cell._launcher_drills` and `cell run` in the
foreground (its signals and exit status) `cell._launcher_run`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cell._authority import AUDIT, AUTHORITY, LAUNCHER, ServiceSpec, start_order
from cell._caps import AuditWriterClient
from cell._childproc import die_with_parent, exited, watch_children_on_the_loop
from cell._config import Settings
from cell._gc import collect_garbage
from cell._launcher_drills import drill_host_for, own_server
from cell._launcher_events import ALARMS, SupervisorEvents
from cell._launcher_grants import GrantWrappers
from cell._launcher_host import Instance, _Host
from cell._launcher_ledger import LedgerQueue
from cell._launcher_mockplc import MockPlcStartError, start_mock_plc
from cell._launcher_runfile import remove_run_file, run_statistics, write_run_file
from cell._launcher_sockets import close_slot, open_listener, serve_slot
from cell._logpump import ChildLogs
from cell._sandbox import ensure_state_folders, settings_for
from cell._serviceusers import (
    ServiceUsersError,
    missing_users,
    prepare_launch,
    service_users,
    spawn_as_user,
    walkable_runtime,
)

log = logging.getLogger("cell.launcher")

READY_TIMEOUT_S = 30.0
# A stop: each process gets STOP_GRACE_S after its SIGTERM, the whole graceful stop at most
# STOP_GRACEFUL_S; then every process left is SIGKILLed, so the cell is down within STOP_BOUND_S.
# Of the graceful stop, LEDGER_RESERVE_S is kept for the ledger and the mock PLC, which stop
# last: a service that hangs before them costs them nothing.
STOP_GRACE_S = 4.0
STOP_GRACEFUL_S = 7.0
LEDGER_RESERVE_S = 1.5
STOP_BOUND_S = 10.0
# After the SIGKILLs: how long the launcher waits for the processes and their log pipes to end.
REAP_S = 1.0
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 30.0
# A service that stayed up this long is considered healthy again; its backoff starts over.
BACKOFF_RESET_AFTER_S = 60.0


class LaunchError(Exception):
    """The cell could not be brought up; the message says which part and why."""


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
        self._instances: dict[str, Instance] = {}
        self._up: dict[str, asyncio.Event] = {spec.name: asyncio.Event() for spec in table}
        self._grants = GrantWrappers(table, self._instances, self._up)
        self._restarts: dict[str, int] = {spec.name: 0 for spec in table}
        self._run_dir = Path()
        self._mock: asyncio.subprocess.Process | None = None
        self._stopping = False
        self._tasks: set[asyncio.Task[Any]] = set()
        self._ledger = LedgerQueue(self._up)
        # Each child's stderr, pumped to its log file and our stdout, never blocking.
        self._logs = ChildLogs(settings.log_dir)
        # Every process spawned, by service name, so a stop can SIGKILL whatever is left.
        self._children: list[tuple[str, asyncio.subprocess.Process]] = []
        self._order: list[ServiceSpec] = list(table)
        self._kill_now = asyncio.Event()
        self._graceful_until = 0.0
        # What a stop had to SIGKILL: "name (pid N)", in the order killed.
        self.killed: list[str] = []
        # Processes spawned ahead of their turn at start-up, waiting for their socket.
        self._prestarted: dict[str, asyncio.subprocess.Process] = {}
        # As root with the service users in place: each service's (uid, gid).
        self._users: dict[str, tuple[int, int]] = {}
        self._events = SupervisorEvents(
            self._instances, self._up, self._ledger, stopping=lambda: self._stopping
        )
        self.ready_after_s = 0.0
        # What the launcher serves itself (`cell._authority.LAUNCHER_SERVES`): the drill bench,
        # in --sim only; outside it there is none to grant.
        self._drills = drill_host_for(settings, python, self._ledger.record, self._logs.follow)

    # ----------------------------------------------------------------- lifecycle

    async def __aenter__(self) -> Launcher:
        started = time.monotonic()
        watch_children_on_the_loop()
        # Collections on this loop's thread only, never on a log or child thread (cell/_gc.py).
        self._spawn(collect_garbage())
        self._ledger.note_unclean_stop(self._settings.state_path)
        self._settings.log_dir.mkdir(parents=True, exist_ok=True)
        self._users = self._service_users()
        # As root with service users, each walks to its own folder here: /run, not root's
        # XDG_RUNTIME_DIR, and the folder itself lets them pass but not list (0711).
        runtime = walkable_runtime() if self._users else None
        self._run_dir = Path(
            tempfile.mkdtemp(prefix="cell-run-", dir=runtime or os.environ.get("XDG_RUNTIME_DIR"))
        )
        os.chmod(self._run_dir, 0o711 if self._users else 0o700)
        ensure_state_folders(self._settings)
        # Each service gets its own folder here (its socket, its settings: the PLC's address
        # only to the PLC gateway); as root, that folder is its user's and nobody else's.
        for spec in self._table:
            folder = self._run_dir / spec.name
            folder.mkdir(mode=0o700)
            fd = os.open(self._settings_file(spec), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as out:
                out.write(settings_for(spec.name, self._settings).to_json())
        order = list(start_order() if self._table is AUTHORITY else self._table)
        self._order = order
        self._logs.start()
        try:
            # Every service's process is spawned at once, so each loads its code while those
            # before it start; it connects only once its socket exists (see `_start`).
            for spec in order:
                self._prestarted[spec.name] = await self._spawn_service(spec)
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
        """Stop every service (holders first, the ledger last) and the mock PLC, within
        STOP_BOUND_S whatever they do: past STOP_GRACEFUL_S, or at `kill_now()`, every process
        left is SIGKILLed (named in `killed`). Idempotent."""
        if self._stopping:
            return
        self._stopping = True
        for task in list(self._tasks):
            task.cancel()
        self._graceful_until = time.monotonic() + STOP_GRACEFUL_S
        graceful = asyncio.ensure_future(self._stop_gracefully())
        kill_now = asyncio.ensure_future(self._kill_now.wait())
        try:
            await asyncio.wait(
                {graceful, kill_now}, timeout=STOP_GRACEFUL_S, return_when="FIRST_COMPLETED"
            )
        finally:
            kill_now.cancel()
            if not graceful.done():
                why = "a second signal" if self._kill_now.is_set() else f"{STOP_GRACEFUL_S:.0f} s"
                log.error("the graceful stop did not end within %s; SIGKILL what is left", why)
                graceful.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await graceful
            for name, process in self._children:
                self._kill(name, process)
            await self._reap()
            self._release()

    def kill_now(self) -> None:
        """End a stop at once: SIGKILL every process left (a second SIGTERM or SIGINT)."""
        self._kill_now.set()

    async def _stop_gracefully(self) -> None:
        if self._drills is not None:
            # A drill going on ends first: it drives the cell that is about to go.
            await self._drills.aclose(grace_s=1.0)
        for spec in reversed(self._order):
            instance = self._instances.get(spec.name)
            if instance is None:
                continue
            if spec.name == AUDIT:
                await self._ledger.record("launcher.stop", "ok", {"services": len(self._instances)})
            code = await self._terminate(instance, 0.0 if spec.name == AUDIT else LEDGER_RESERVE_S)
            if spec.name != AUDIT:
                await self._ledger.record(
                    "service.stop", "ok", {"service": spec.name, "exit_code": code}
                )
        for name, process in self._prestarted.items():
            await self._terminate_process(process, name)
        self._prestarted.clear()
        if self._mock is not None:
            await self._terminate_process(self._mock, "mockplc")

    async def _reap(self) -> None:
        """Wait a little for the processes to be reaped and their log pipes to end."""
        deadline = time.monotonic() + REAP_S
        for _name, process in self._children:
            await exited(process, max(0.0, deadline - time.monotonic()))
        await self._logs.drain(max(0.0, deadline - time.monotonic()))

    def _release(self) -> None:
        for instance in self._instances.values():
            close_slot(instance)
        self._logs.close(REAP_S)
        shutil.rmtree(self._run_dir, ignore_errors=True)
        remove_run_file(self._settings.state_path)

    def statistics(self) -> dict[str, object]:
        """What runs, with pids and restart counts, for diagnostics and tests."""
        return run_statistics(
            self._settings,
            run_dir=self._run_dir,
            ready_after_s=self.ready_after_s,
            mockplc_pid=self._mock.pid if self._mock else None,
            services={
                name: {
                    "pid": inst.process.pid if inst.process else None,
                    "generation": inst.generation,
                    "restarts": self._restarts[name],
                    "up": self._up[name].is_set(),
                }
                for name, inst in self._instances.items()
            },
            drills=self._drills.statistics() if self._drills is not None else None,
        )

    async def wait_up(self, name: str, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the named service is (again) up."""
        await asyncio.wait_for(self._up[name].wait(), timeout_s)

    # ----------------------------------------------------------------- grants

    # The service hosts (`_Host`) ask for grants here; the wrappers are kept by `self._grants`.
    async def _wrap_grant(self, holder: str, capability: str, wait: bool = False) -> Any:
        if self._grants.issuer_of(holder, capability) == LAUNCHER:
            return self._grants.wrap_own(holder, capability, own_server(capability, self._drills))
        return await self._grants.wrap(holder, capability, wait)

    def _not_yet(self, holder: str, capability: str, issuer: str) -> Any:
        return self._grants.not_yet(holder, capability, issuer)

    # ----------------------------------------------------------------- processes

    async def _start(self, spec: ServiceSpec) -> None:
        generation = (
            self._instances[spec.name].generation + 1 if spec.name in self._instances else 1
        )
        instance = Instance(spec=spec, generation=generation)
        self._instances[spec.name] = instance
        socket_path = self._socket_path(spec)
        instance.listener = open_listener(socket_path, owner=self._users.get(spec.name))
        instance.accepting = asyncio.ensure_future(
            serve_slot(
                instance, self._uid_of(spec), lambda: _Host(self, instance), self._ledger.record
            )
        )
        prestarted = self._prestarted.pop(spec.name, None) if generation == 1 else None
        instance.process = prestarted or await self._spawn_service(spec)
        instance.spawned.set_result(instance.process)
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
            await self._ledger.connect(AuditWriterClient(minted.writer))
        if spec.name == ALARMS:
            await self._events.push()  # a restarted alarm service learns what is in force
        if generation > 1:
            self._spawn(self._events.end_restart_event(spec.name))
        action = "service.start" if generation == 1 else "service.restart"
        await self._ledger.record(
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
        # A folder per service: only that service's user may enter it.
        return self._run_dir / spec.name / "host.sock"

    def _settings_file(self, spec: ServiceSpec) -> Path:
        return self._run_dir / spec.name / "settings.json"

    def _service_users(self) -> dict[str, tuple[int, int]]:
        """As root: the (uid, gid) each service runs as; {} when every service runs as us."""
        if os.geteuid() != 0:
            return {}
        missing = missing_users()
        if not missing:
            return service_users()
        if not self._settings.sim:
            raise LaunchError(
                f"running as root, but the service users {', '.join(missing)} do not exist: "
                "run `cell setup users` (each service runs as its own user)"
            )
        log.warning(
            "sim as root without service users (%s): every service runs as root with its "
            "capabilities dropped; run `cell setup users`",
            ", ".join(missing),
        )
        return {}

    def _uid_of(self, spec: ServiceSpec) -> int:
        return self._users[spec.name][0] if spec.name in self._users else os.getuid()

    async def _spawn_service(self, spec: ServiceSpec) -> asyncio.subprocess.Process:
        """Spawn a service's process; it connects to its socket as soon as that exists."""
        if spec.name in self._users:
            return await self._spawn_as_user(spec, *self._users[spec.name])
        process = await asyncio.create_subprocess_exec(
            self._python,
            "-m",
            spec.module,
            "--host-socket",
            str(self._socket_path(spec)),
            "--settings",
            str(self._settings_file(spec)),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            preexec_fn=die_with_parent,
        )
        self._follow(spec.name, process)
        return process

    async def _spawn_as_user(
        self, spec: ServiceSpec, uid: int, gid: int
    ) -> asyncio.subprocess.Process:
        """Spawn a service as its own user, handed descriptors for all it must reach."""
        launch = prepare_launch(
            spec.name,
            spec.module,
            settings_for(spec.name, self._settings),
            self._run_dir / spec.name,
            uid,
            gid,
        )
        try:
            process = await spawn_as_user(launch, spec.name, die_with_parent)
        except ServiceUsersError as err:
            raise LaunchError(str(err)) from err
        finally:
            launch.close()
        self._follow(spec.name, process)
        return process

    async def _watch(self, instance: Instance) -> None:
        assert instance.process is not None
        code = await instance.process.wait()
        if self._stopping or self._instances.get(instance.spec.name) is not instance:
            return
        name = instance.spec.name
        self._up[name].clear()
        cut = await self._grants.revoke_for(name, f"{name} exited with code {code}")
        close_slot(instance)
        log.error(
            "service died; its capabilities are revoked and it will be restarted",
            extra={"service_name": name, "exit_code": code, "revoked": cut},
        )
        await self._ledger.record(
            "service.crash", "crashed", {"service": name, "exit_code": code, "revoked": cut}
        )
        await self._events.restarted(name)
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

    async def _terminate(self, instance: Instance, reserve_s: float = 0.0) -> int | None:
        self._up[instance.spec.name].clear()
        await self._grants.revoke_for(instance.spec.name, f"{instance.spec.name} stopped")
        code = None
        if instance.process is not None:
            code = await self._terminate_process(instance.process, instance.spec.name, reserve_s)
        close_slot(instance)
        return code

    async def _terminate_process(
        self, process: asyncio.subprocess.Process, name: str, reserve_s: float = 0.0
    ) -> int:
        """SIGTERM, STOP_GRACE_S (in a stop: no longer than leaves `reserve_s` of the graceful
        stop to what comes after), SIGKILL. Waits on the exit itself, not `process.wait()`,
        which also waits for the end of the log pipe (held open by anything the child left)."""
        grace_s = STOP_GRACE_S
        if self._stopping:
            grace_s = min(grace_s, self._graceful_until - reserve_s - time.monotonic())
        if process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                process.terminate()
            if not await exited(process, max(0.0, grace_s)):
                self._kill(name, process)
                await exited(process, REAP_S)
        return process.returncode if process.returncode is not None else -1

    def _kill(self, name: str, process: asyncio.subprocess.Process) -> None:
        if process.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            process.kill()
            self.killed.append(f"{name} (pid {process.pid})")
            log.error("SIGKILLed %s (pid %d): it did not stop in time", name, process.pid)

    def _follow(self, name: str, process: asyncio.subprocess.Process) -> None:
        """Keep the process for the stop, and pump its stderr to its log file and our stdout."""
        self._children.append((name, process))
        assert process.stderr is not None
        self._logs.follow(name, process.stderr)

    async def _start_mock_plc(self) -> None:
        try:
            await start_mock_plc(self._settings, self._python, self._adopt_mock)
        except MockPlcStartError as err:
            raise LaunchError(str(err)) from err

    def _adopt_mock(self, process: asyncio.subprocess.Process) -> None:
        self._mock = process
        self._follow("mockplc", process)

    # ----------------------------------------------------------------- helpers

    async def _verify_ledger_forever(self) -> None:
        await self._events.verify_ledger_forever()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _write_run_file(self) -> None:
        write_run_file(self._settings.state_path, self.statistics())
