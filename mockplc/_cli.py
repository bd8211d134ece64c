"""`python -m mockplc`: serve the mock, or inject/clear faults in a running one."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import NoReturn

from mockplc._control import ControlUnavailableError, default_control_path, request_control
from mockplc._docs import render_reference
from mockplc._faultargs import args_from_words, fault_spec
from mockplc._faulttable import FAULT_SPECS
from mockplc._faulttypes import FaultError
from mockplc._opcua_security import MockOpcUaSecurity, MockSecurityError, read_user_file
from mockplc._plc import MockPlc
from mockplc._plctypes import MockPlcConfig
from mockplc._socketcand import DEFAULT_BUS_NAME, DEFAULT_CAN_PORT

_log = logging.getLogger("mockplc")
_USAGE_ERROR = 2
_RESERVED_LOG_KEYS = frozenset({"ts", "service", "level", "logger", "msg", "exc"})


class _JsonLogFormatter(logging.Formatter):
    """One JSON object per line, tagged with the service name (the project's log shape)."""

    def format(self, record: logging.LogRecord) -> str:
        created = datetime.fromtimestamp(record.created, UTC)
        entry: dict[str, object] = {
            "ts": created.strftime("%Y-%m-%dT%H:%M:%S.") + f"{int(record.msecs):03d}Z",
            "service": "mockplc",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            entry.update({k: v for k, v in fields.items() if k not in _RESERVED_LOG_KEYS})
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def _configure_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonLogFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    # pymodbus logs every frame at debug; only its warnings matter to someone running the mock.
    logging.getLogger("pymodbus").setLevel(logging.WARNING)
    # asyncua logs every request and publish at info; its warnings say what matters.
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    # canopen logs each PDO it reads and each NMT change at info; python-can its bus at info.
    logging.getLogger("canopen").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2, no usage dump)."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"mockplc: error: {message}\n")
        raise SystemExit(_USAGE_ERROR)


def _fail(message: str, code: int = _USAGE_ERROR) -> int:
    sys.stderr.write(f"mockplc: error: {message}\n")
    return code


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {port}")
    return port


def _index(text: str) -> int:
    try:
        index = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a journal index, got {text!r}") from None
    if index < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {index}")
    return index


def _build_parser() -> _Parser:
    parser = _Parser(prog="python -m mockplc", description="Mock cell PLC with fault injection.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def with_control(sub: argparse.ArgumentParser) -> None:
        sub.add_argument(
            "--control",
            type=Path,
            default=default_control_path(),
            metavar="PATH",
            help=f"control socket (default {default_control_path()})",
        )

    serve = commands.add_parser("serve", help="run the mock PLC (Modbus TCP + control socket)")
    serve.add_argument("--address", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=_port, default=5020, help="Modbus TCP port (0: any free)")
    serve.add_argument(
        "--opcua-port",
        type=_port,
        default=None,
        help="also serve the register map over OPC UA on this port (0: any free; default off)",
    )
    serve.add_argument(
        "--opcua-security",
        choices=("none", "sign_and_encrypt"),
        default="none",
        help="none (default) or Basic256Sha256 SignAndEncrypt only, with --opcua-pki",
    )
    serve.add_argument(
        "--opcua-pki",
        type=Path,
        default=None,
        metavar="DIR",
        help="the secured endpoint's folder: own/ (its certificate, made when missing) and "
        "trusted/ (the client certificates it accepts)",
    )
    serve.add_argument(
        "--opcua-trust-on-first-use",
        action="store_true",
        help="file an unknown client certificate under trusted/ instead of refusing it (sim)",
    )
    serve.add_argument(
        "--opcua-user-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="accept only this user (file mode 0600: name on line 1, password on line 2)",
    )
    serve.add_argument(
        "--can-port",
        type=_port,
        default=DEFAULT_CAN_PORT,
        help=f"socketcand port of the simulated drives' CAN bus (0: any free; default "
        f"{DEFAULT_CAN_PORT})",
    )
    serve.add_argument(
        "--can-bus",
        default=DEFAULT_BUS_NAME,
        metavar="NAME",
        help=f"the bus name socketcand clients open (default {DEFAULT_BUS_NAME})",
    )
    serve.add_argument("--seed", type=int, default=0, help="seed of the part-yield generator")
    serve.add_argument("--scan-ms", type=int, default=10, help="PLC scan period in ms")
    serve.add_argument("--log-level", default="info", choices=("debug", "info", "warning"))
    with_control(serve)

    kinds = "; ".join(spec.usage() for spec in FAULT_SPECS)
    inject = commands.add_parser("inject", help="inject a fault", epilog=f"kinds: {kinds}")
    inject.add_argument("kind", help="fault kind (see `kinds`)")
    inject.add_argument("args", nargs="*", help="arguments, positional or NAME=VALUE")
    with_control(inject)

    clear = commands.add_parser("clear", help="clear one fault kind, or --all")
    clear.add_argument("kind", nargs="?", help="fault kind to clear")
    clear.add_argument("--all", action="store_true", help="clear every fault")
    with_control(clear)

    status = commands.add_parser(
        "status", help="print active faults, registers and the newest journal entries as JSON"
    )
    with_control(status)

    journal = commands.add_parser(
        "journal", help="print the journal of executed commands, one JSON object per line"
    )
    journal.add_argument(
        "--since",
        type=_index,
        default=0,
        metavar="N",
        help="only the entries with an index above N (default 0: every entry kept)",
    )
    with_control(journal)

    drives = commands.add_parser(
        "drives", help="print the simulated drives' NMT and CiA 402 states as JSON"
    )
    with_control(drives)

    can_journal = commands.add_parser(
        "can-journal",
        help="print the frames the drives received, one JSON object per line",
    )
    can_journal.add_argument(
        "--since",
        type=_index,
        default=0,
        metavar="N",
        help="only the entries with an index above N (default 0: every entry kept)",
    )
    with_control(can_journal)

    commands.add_parser("kinds", help="list fault kinds and their arguments")
    commands.add_parser("docs", help="print the generated reference tables (markdown)")
    return parser


async def _serve(config: MockPlcConfig) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    async with MockPlc(config) as plc:
        host, port = plc.modbus_address
        ready: dict[str, object] = {
            "service": "mockplc",
            "msg": "ready",
            "modbus_address": host,
            "modbus_port": port,
            "control_path": str(plc.control_path),
        }
        if plc.opcua_endpoint is not None:
            ready["opcua_endpoint"] = plc.opcua_endpoint
        if plc.can_address is not None:
            ready["can_address"], ready["can_port"] = plc.can_address
            ready["can_bus"] = plc.can_bus_name
        if plc.opcua_certificate is not None:
            ready["opcua_certificate"] = str(plc.opcua_certificate)
        _log.info("ready", extra={"fields": ready})
        # The same line on stdout, for whoever started us and waits for it.
        print(json.dumps(ready), flush=True)
        stopped_by_signal = asyncio.create_task(stop.wait())
        stopped_by_error = asyncio.create_task(plc.wait_closed())
        await asyncio.wait(
            {stopped_by_signal, stopped_by_error}, return_when=asyncio.FIRST_COMPLETED
        )
        stopped_by_signal.cancel()
        stopped_by_error.cancel()
        _log.info("stopping")
    _log.info("stopped")


def _run_serve(ns: argparse.Namespace) -> int:
    _configure_logging(ns.log_level)
    if not ns.address:
        return _fail("--address must name an interface (127.0.0.1 unless you mean otherwise)")
    if ns.scan_ms < 1:
        return _fail("--scan-ms must be at least 1")
    if not ns.can_bus or len(ns.can_bus) > 16 or not ns.can_bus.isprintable() or " " in ns.can_bus:
        return _fail("--can-bus must be 1..16 printable characters without spaces")
    try:
        security = _opcua_security(ns)
    except (MockSecurityError, OSError) as err:
        return _fail(f"--opcua-user-file: {err}")
    if isinstance(security, str):
        return _fail(security)
    config = MockPlcConfig(
        address=ns.address,
        port=ns.port,
        scan_period_ms=ns.scan_ms,
        seed=ns.seed,
        control_path=ns.control,
        opcua_port=ns.opcua_port,
        opcua_security=security,
        can_port=ns.can_port,
        can_bus_name=ns.can_bus,
    )
    try:
        asyncio.run(_serve(config))
    except OSError as err:
        _log.error("cannot start", extra={"fields": {"error": str(err)}})
        return 1
    except Exception:
        _log.exception("stopped on an internal error")
        return 1
    return 0


def _opcua_security(ns: argparse.Namespace) -> MockOpcUaSecurity | str | None:
    """The secured endpoint's settings from the flags; a usage error as text."""
    if ns.opcua_security == "none":
        if ns.opcua_pki or ns.opcua_trust_on_first_use or ns.opcua_user_file:
            return (
                "--opcua-pki, --opcua-trust-on-first-use and --opcua-user-file need "
                "--opcua-security sign_and_encrypt"
            )
        return None
    if ns.opcua_port is None:
        return "--opcua-security needs --opcua-port"
    if ns.opcua_pki is None:
        return "--opcua-security sign_and_encrypt needs --opcua-pki DIR"
    username, password = ("", "")
    if ns.opcua_user_file is not None:
        username, password = read_user_file(ns.opcua_user_file)
    return MockOpcUaSecurity(
        ns.opcua_pki.resolve(),
        trust_on_first_use=ns.opcua_trust_on_first_use,
        username=username,
        password=password,
    )


class _Refused(Exception):
    """The mock refused the request as a real cell would (exit 1, not a usage error)."""


def _ask(path: Path, request: dict[str, object]) -> dict[str, object]:
    reply = request_control(path, request)
    if reply.get("ok") is True:
        return reply
    if reply.get("refused") is True:
        raise _Refused(str(reply.get("error")))
    raise FaultError(str(reply.get("error")))


def _run_inject(ns: argparse.Namespace) -> int:
    # Checked here first, so a typo is reported even when no mock is running.
    args = args_from_words(ns.kind, ns.args)
    reply = _ask(ns.control, {"op": "inject", "kind": ns.kind, "args": args})
    # An argument the mock chose from the cell's state (local-start's program) is in its reply.
    used = {
        **args,
        **{p.name: reply[p.name] for p in fault_spec(ns.kind).params if p.name in reply},
    }
    shown = " ".join(f"{name}={value}" for name, value in used.items())
    print(f"ok: {ns.kind} {shown}".rstrip())
    return 0


def _run_clear(ns: argparse.Namespace) -> int:
    if ns.all == (ns.kind is not None):
        raise FaultError("clear takes one fault kind or --all")
    if ns.all:
        cleared = _ask(ns.control, {"op": "clear", "all": True}).get("cleared")
        names = ", ".join(str(kind) for kind in cleared) if isinstance(cleared, list) else ""
        print(f"ok: cleared {names or 'nothing'}")
        return 0
    if fault_spec(ns.kind).momentary:
        raise FaultError(f"{ns.kind} is a momentary button press; there is nothing to clear")
    if _ask(ns.control, {"op": "clear", "kind": ns.kind}).get("was_active"):
        print(f"ok: {ns.kind} cleared")
    else:
        print(f"ok: {ns.kind} was not active")
    return 0


def _run_status(ns: argparse.Namespace) -> int:
    print(json.dumps(_ask(ns.control, {"op": "status"}), indent=2))
    return 0


def _run_journal(ns: argparse.Namespace) -> int:
    entries = _ask(ns.control, {"op": "journal", "since": ns.since}).get("entries")
    if not isinstance(entries, list):
        raise ControlUnavailableError(f"the mock PLC at {ns.control} sent no journal entries")
    for entry in entries:
        print(json.dumps(entry))
    return 0


def _run_drives(ns: argparse.Namespace) -> int:
    print(json.dumps(_ask(ns.control, {"op": "drives"}).get("drives"), indent=2))
    return 0


def _run_can_journal(ns: argparse.Namespace) -> int:
    entries = _ask(ns.control, {"op": "can-journal", "since": ns.since}).get("entries")
    if not isinstance(entries, list):
        raise ControlUnavailableError(f"the mock PLC at {ns.control} sent no CAN journal")
    for entry in entries:
        print(json.dumps(entry))
    return 0


def _run_kinds(ns: argparse.Namespace) -> int:
    for spec in FAULT_SPECS:
        print(f"{spec.usage():40} {spec.doc}")
    return 0


def _run_docs(ns: argparse.Namespace) -> int:
    sys.stdout.write(render_reference())
    return 0


_COMMANDS = {
    "serve": _run_serve,
    "inject": _run_inject,
    "clear": _run_clear,
    "status": _run_status,
    "journal": _run_journal,
    "drives": _run_drives,
    "can-journal": _run_can_journal,
    "kinds": _run_kinds,
    "docs": _run_docs,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `python -m mockplc`; returns the exit code."""
    ns = _build_parser().parse_args(argv)
    # The one place errors become exit codes: one line on stderr, never a traceback.
    try:
        return _COMMANDS[ns.command](ns)
    except _Refused as err:
        return _fail(str(err), code=1)
    except (FaultError, ControlUnavailableError) as err:
        return _fail(str(err))
