"""The mock PLC as the launcher starts it for `cell run --sim`: its command line and its ports.

The mock runs as a child process of its own (`python -m mockplc serve`), started before the
services so that the PLC gateway finds it; the launcher waits until every port it serves is open.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable

from cell._childproc import die_with_parent
from cell._config import Settings, default_mockplc_control

# How long the mock may take to open every port it serves.
MOCK_START_S = 15.0


class MockPlcStartError(Exception):
    """The mock PLC could not be started; the message says why."""


async def start_mock_plc(
    settings: Settings, python: str, adopt: Callable[[asyncio.subprocess.Process], None]
) -> None:
    """Start the mock and wait until its ports are open; `adopt` takes the process at once, so
    the launcher stops it even when the start fails."""
    if port_open(settings.plc_host, settings.plc_port):
        raise MockPlcStartError(
            f"cannot start the mock PLC: {settings.plc_host}:{settings.plc_port} "
            "is already in use (another cell running? use --plc-port)"
        )
    if port_open(settings.plc_host, settings.mockplc_can_port):
        raise MockPlcStartError(
            f"cannot start the mock PLC: its CAN port {settings.plc_host}:"
            f"{settings.mockplc_can_port} is already in use (another cell running? use "
            "--mockplc-can-port)"
        )
    ports = mock_plc_ports(settings)
    process = await asyncio.create_subprocess_exec(
        *mock_plc_argv(settings, python),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
        preexec_fn=die_with_parent,
    )
    adopt(process)
    deadline = time.monotonic() + MOCK_START_S
    while time.monotonic() < deadline:
        if process.returncode is not None:
            raise MockPlcStartError(
                f"the mock PLC exited with code {process.returncode} "
                f"(is port {settings.plc_port} already in use?)"
            )
        if all(port_open(settings.plc_host, port) for port in ports):
            return
        await asyncio.sleep(0.05)
    raise MockPlcStartError(f"the mock PLC did not open its ports {ports} within 15 s")


def mock_plc_ports(settings: Settings) -> list[int]:
    """The TCP ports the mock serves: Modbus, socketcand, and OPC UA when the gateway uses it."""
    # The mock serves OPC UA only when the gateway uses it: asyncua costs ~0.7 s CPU to start.
    ports = [settings.plc_port, settings.mockplc_can_port]
    if settings.plc_protocol == "opcua":
        ports.append(settings.mockplc_opcua_port)
    return ports


def mock_plc_argv(settings: Settings, python: str) -> list[str]:
    """The mock's command line: where it listens, its control socket and its seed."""
    control = settings.mockplc_control or default_mockplc_control()
    opcua_args: list[str] = []
    if settings.plc_protocol == "opcua":
        opcua_args = ["--opcua-port", str(settings.mockplc_opcua_port)]
        opcua_args += _mock_opcua_security_args(settings)
    return [
        python,
        "-m",
        "mockplc",
        "serve",
        "--address",
        settings.plc_host,
        "--port",
        str(settings.plc_port),
        "--can-port",
        str(settings.mockplc_can_port),
        "--can-bus",
        settings.canopen_channel,
        *opcua_args,
        "--control",
        control,
        "--seed",
        str(settings.mockplc_seed),
    ]


def port_open(host: str, port: int) -> bool:
    """Whether something accepts TCP connections on host:port now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((host, port)) == 0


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
