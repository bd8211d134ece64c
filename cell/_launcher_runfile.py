"""The launcher's run file, `<state-dir>/run.json`: what runs and where the cell answers.

Written after every start and restart and removed at a clean stop, so a run file found at start
means the launcher before was killed (`launcher.unclean_stop`). Clients such as the drill runner
read where the cell answers from it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

from cell._config import Settings, default_mockplc_control

RUN_FILE = "run.json"


def console_url(settings: Settings) -> str:
    """Where the console answers, as its clients reach it."""
    scheme = "https" if settings.web_tls_cert else "http"
    return f"{scheme}://{settings.web_host}:{settings.web_port}"


def endpoints(settings: Settings) -> dict[str, object]:
    """Where the cell answers: the console, the MES endpoint, the PLC, the drives' CAN bus (sim),
    the mock's control."""
    return {
        "web": console_url(settings),
        "opcua": f"opc.tcp://{settings.opcua_host}:{settings.opcua_port}",
        "plc": {
            "protocol": settings.plc_protocol,
            "host": settings.plc_host,
            "port": settings.plc_port,
        },
        # The simulated drives' CAN bus, served by the mock over socketcand (sim only).
        "can": {
            "interface": "socketcand",
            "host": settings.plc_host,
            "port": settings.mockplc_can_port,
            "channel": settings.canopen_channel,
        }
        if settings.sim
        else None,
        "mockplc_control": (settings.mockplc_control or default_mockplc_control())
        if settings.sim
        else None,
    }


def run_statistics(
    settings: Settings,
    *,
    run_dir: Path,
    ready_after_s: float,
    mockplc_pid: int | None,
    services: Mapping[str, object],
    drills: Mapping[str, object] | None,
) -> dict[str, object]:
    """The run file's content: pids, restart counts, endpoints."""
    return {
        "launcher_pid": os.getpid(),
        # Where the cell answers, for its clients (the drill runner finds the mock here).
        "sim": settings.sim,
        "endpoints": endpoints(settings),
        "run_dir": str(run_dir),
        "ready_after_s": ready_after_s,
        "mockplc_pid": mockplc_pid,
        "services": dict(services),
        **({"drills": dict(drills)} if drills is not None else {}),
    }


def write_run_file(state_path: Path, content: Mapping[str, object]) -> None:
    """Replace the run file in one step (a reader never sees half of it)."""
    path = state_path / RUN_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(content, indent=2))
    tmp.replace(path)


def remove_run_file(state_path: Path) -> None:
    """Remove the run file at a clean stop."""
    (state_path / RUN_FILE).unlink(missing_ok=True)
