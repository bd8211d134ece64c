"""The cell a run drives: a running simulated cell found by its run.json, or a fresh
`cell run --sim` of the runner's own on free loopback ports with a state folder of its own."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 15.0
# Stale PLC data reads as unsafe after this long: the cell shares two cores with the runner (and
# maybe a browser), and a stall of a few hundred ms must not trip safety mid-drill.
PLC_DATA_AGE_MS = 500
# Likewise a drive's heartbeat (300 ms by default) and the drive board: a stall of the mock or the
# CANopen gateway would latch a heartbeat loss nobody injected, and the cell would run no job.
DRIVE_HEARTBEAT_TIMEOUT_MS = 1500
DRIVE_DATA_AGE_MS = 1000


class CellRefused(Exception):
    """The cell is not one drills may run against (not simulated, not found, not matching)."""


class CellStartError(Exception):
    """A fresh cell did not come up."""


@dataclass(frozen=True, slots=True)
class CellHandle:
    """Where a simulated cell answers, from its launcher's run.json."""

    url: str
    state_dir: Path
    fresh: bool
    log_path: Path | None = None

    def run_info(self) -> dict[str, Any]:
        """The launcher's run.json as it reads now ({} while it is being rewritten)."""
        try:
            info = json.loads((self.state_dir / "run.json").read_text())
        except (OSError, ValueError):
            return {}
        return info if isinstance(info, dict) else {}

    @property
    def endpoints(self) -> dict[str, Any]:
        """run.json's endpoints: web, opcua, plc, mockplc_control."""
        return dict(self.run_info().get("endpoints") or {})

    def services(self) -> dict[str, dict[str, Any]]:
        """run.json's services: {name: {pid, generation, up, ...}}."""
        return dict(self.run_info().get("services") or {})

    def describe(self, plc_protocol: str | None = None) -> dict[str, Any]:
        """The cell as a run's report names it."""
        plc = self.endpoints.get("plc") or {}
        return {
            "url": self.url,
            "fresh": self.fresh,
            "plc_protocol": plc_protocol or plc.get("protocol", ""),
            "version": _version(),
            "state_dir": str(self.state_dir),
        }


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("cell-supervisor")
    except metadata.PackageNotFoundError:
        return ""


def _same_url(a: str, b: str) -> bool:
    def norm(url: str) -> str:
        return url.rstrip("/").replace("://localhost:", "://127.0.0.1:")

    return norm(a) == norm(b)


def attach(url: str | None, state_dir: Path | None) -> CellHandle:
    """The running cell at `url` whose launcher writes `state_dir`/run.json; CellRefused unless
    that file exists, says `sim: true`, names this URL and its launcher lives."""
    folder = state_dir or Path(".cell-sim")
    path = folder / "run.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise CellRefused(
            f"no {path}: is a cell running with --state-dir {folder}? (give the cell's --state-dir)"
        ) from err
    except (OSError, ValueError) as err:
        raise CellRefused(f"{path} cannot be read: {err}") from err
    if not isinstance(info, dict) or info.get("sim") is not True:
        raise CellRefused(
            f"the cell of {folder} is not simulated ({path} says sim: {info.get('sim')!r}); "
            "drills inject faults and run only against `cell run --sim`"
        )
    web = str((info.get("endpoints") or {}).get("web") or "")
    if url is not None and not _same_url(url, web):
        raise CellRefused(f"--cell {url} is not the cell of {folder}, which answers at {web}")
    pid = info.get("launcher_pid")
    if isinstance(pid, int) and not _alive(pid):
        raise CellRefused(f"{path} is stale: its launcher (pid {pid}) is not running")
    return CellHandle(url=web.rstrip("/"), state_dir=folder, fresh=False)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@contextlib.asynccontextmanager
async def fresh_cell(
    log_dir: Path | None, plc_protocol: str = "modbus", log_name: str = "cell-run.log"
) -> AsyncIterator[CellHandle]:
    """A `cell run --sim` of its own until the block ends (SIGTERM, then waited for)."""
    state_root = Path(tempfile.mkdtemp(prefix="drill-cell-"))  # 0700
    # A Unix socket path must stay short (108 bytes): its own folder directly under /tmp.
    control_dir = Path(tempfile.mkdtemp(prefix="drill-", dir="/tmp"))
    state_dir = state_root / "state"
    if log_dir is not None:
        os.makedirs(log_dir, exist_ok=True)
        log_path = log_dir / log_name
    else:
        log_path = state_root / log_name
    web_port = _free_port()
    command = [
        sys.executable,
        "-m",
        "cell",
        "run",
        "--sim",
        "--state-dir",
        str(state_dir),
        "--web-port",
        str(web_port),
        "--opcua-port",
        str(_free_port()),
        "--plc-port",
        str(_free_port()),
        "--plc-protocol",
        plc_protocol,
        "--mockplc-opcua-port",
        str(_free_port()),
        "--mockplc-can-port",
        str(_free_port()),
        "--mockplc-control",
        str(control_dir / "control.sock"),
        "--plc-data-age-ms",
        str(PLC_DATA_AGE_MS),
        "--canopen-heartbeat-ms",
        str(DRIVE_HEARTBEAT_TIMEOUT_MS),
        "--canopen-data-age-ms",
        str(DRIVE_DATA_AGE_MS),
    ]
    process: asyncio.subprocess.Process | None = None
    try:
        with log_path.open("wb") as log_file:
            process = await asyncio.create_subprocess_exec(
                *command, stdout=log_file, stderr=asyncio.subprocess.STDOUT, cwd=ROOT
            )
        log.info("fresh cell starting (pid %d), log %s", process.pid, log_path)
        started = asyncio.get_running_loop().time()
        await _wait_ready(process, log_path)
        log.info("fresh cell ready in %.1f s", asyncio.get_running_loop().time() - started)
        yield CellHandle(
            url=f"http://127.0.0.1:{web_port}", state_dir=state_dir, fresh=True, log_path=log_path
        )
    finally:
        if process is not None:
            stopping = asyncio.get_running_loop().time()
            await _stop(process)
            log.info("fresh cell stopped in %.1f s", asyncio.get_running_loop().time() - stopping)
        shutil.rmtree(control_dir, ignore_errors=True)
        shutil.rmtree(state_root, ignore_errors=True)


async def _wait_ready(process: asyncio.subprocess.Process, log_path: Path) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + READY_TIMEOUT_S
    while loop.time() < deadline:
        text = await asyncio.to_thread(log_path.read_text, errors="replace")
        if "cell ready" in text:
            return
        if process.returncode is not None:
            raise CellStartError(f"cell run exited ({process.returncode}): {text[-2000:]}")
        await asyncio.sleep(0.1)
    raise CellStartError(f"cell run not ready after {READY_TIMEOUT_S:.0f} s (log {log_path})")


async def _stop(process: asyncio.subprocess.Process) -> None:
    if process.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            process.send_signal(signal.SIGTERM)
        try:
            async with asyncio.timeout(STOP_TIMEOUT_S):
                await process.wait()
        except TimeoutError:
            log.warning(
                "fresh cell (pid %d) ignored SIGTERM for %.0f s: killed",
                process.pid,
                STOP_TIMEOUT_S,
            )
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
