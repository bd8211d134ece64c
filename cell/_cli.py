"""The `cell` command line: run the cell, drive the mock PLC, check the ledger, render docs."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cell._authority import render_markdown, splice_into
from cell._config import ConfigError, Settings, load_settings

_RUN_FLAGS = {
    "state_dir": ("--state-dir", str, "databases, keys and logs (sim default: ./.cell-sim)"),
    "web_host": ("--web-host", str, "console bind address (default 127.0.0.1)"),
    "web_port": ("--web-port", int, "console port (default 8080)"),
    "opcua_host": ("--opcua-host", str, "OPC UA bind address (default 127.0.0.1)"),
    "opcua_port": ("--opcua-port", int, "OPC UA port (default 4840)"),
    "plc_host": ("--plc-host", str, "PLC address (sim: the mock binds here; default 127.0.0.1)"),
    "plc_port": ("--plc-port", int, "PLC Modbus TCP port (sim default 5020)"),
    "plc_protocol": ("--plc-protocol", str, "PLC link: modbus (default) or opcua"),
    "poll_period_ms": ("--poll-ms", int, "PLC poll period in ms (default 20)"),
    "plc_data_age_limit_ms": (
        "--plc-data-age-ms",
        int,
        "PLC data older than this reads DATA_STALE (default 200)",
    ),
    "mockplc_control": ("--mockplc-control", str, "control socket of the mock PLC (sim)"),
    "mockplc_opcua_port": ("--mockplc-opcua-port", int, "mock PLC OPC UA port (sim default 4841)"),
    "canopen_heartbeat_timeout_ms": (
        "--canopen-heartbeat-ms",
        int,
        "a drive whose heartbeat is older is lost (default 300)",
    ),
    "canopen_data_age_limit_ms": (
        "--canopen-data-age-ms",
        int,
        "a copy of the drive state older than this reads as unknown (default 500)",
    ),
    "mockplc_can_port": (
        "--mockplc-can-port",
        int,
        "mock PLC socketcand CAN port (sim default 29536)",
    ),
}


def _add_settings_flags(command: argparse.ArgumentParser) -> None:
    """--config and the flags on top of it, as `cell run` takes them."""
    command.add_argument("--config", type=Path, default=None, help="TOML config file")
    for key, (flag, kind, text) in _RUN_FLAGS.items():
        command.add_argument(flag, dest=key, type=kind, default=None, help=text)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cell",
        description="Supervisor for one robot cell. It is NOT a safety function: the safety PLC, "
        "the robot's safety controller and the hard-wired e-stop remain the safety layer.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True

    run = commands.add_parser("run", help="start every service of the cell")
    run.add_argument(
        "--sim", action="store_true", help="also start the mock PLC and simulated cell"
    )
    _add_settings_flags(run)
    run.add_argument(
        "--unconfined",
        dest="security_confine",
        action="store_false",
        default=None,
        help="sim only: the services skip their OS confinement (benchmarks, diagnosis)",
    )

    commands.add_parser(
        "mockplc",
        help="run or drive the mock PLC: serve | inject KIND ... | clear KIND|--all | status",
        add_help=False,
    )

    commands.add_parser(
        "drill",
        help="fault drills against a simulated cell: run FILE|DIR... | run --all | list | check",
        add_help=False,
    )

    sandbox = commands.add_parser(
        "sandbox", help="show what each service may reach, or run a command confined as one"
    )
    sandbox.add_argument("action", choices=["show", "exec"], help="show | exec SERVICE -- CMD")
    sandbox.add_argument("service", nargs="?", default=None, help="exec: the service to be")
    sandbox.epilog = "exec: cell sandbox exec SERVICE [FLAGS] -- COMMAND [ARG ...]"
    sandbox.add_argument("--sim", action="store_true", help="as `cell run --sim` would run it")
    _add_settings_flags(sandbox)

    setup = commands.add_parser("setup", help="machine setup: `cell setup users` (as root)")
    setup.add_argument("what", choices=["users"], help="users: one Unix user per service")

    docs = commands.add_parser("docs", help="print generated documentation")
    docs.add_argument("which", choices=["authority"], help="authority: the table as built")
    docs.add_argument("--write", type=Path, default=None, help="update this Markdown file in place")

    from cell.audit import add_audit_commands

    add_audit_commands(commands)

    from cell.approval import add_user_commands

    add_user_commands(commands)

    from cell._certs import add_certs_commands

    add_certs_commands(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `cell` command."""
    args_list = sys.argv[1:] if argv is None else argv
    if args_list[:1] == ["mockplc"]:
        # The mock is its own program (it imports nothing of the supervisor); hand over to it.
        os.execv(sys.executable, [sys.executable, "-m", "mockplc", *args_list[1:]])
    if args_list[:1] == ["drill"]:
        # The drill runner is a client of the cell from the outside (`python -m drills`).
        os.execv(sys.executable, [sys.executable, "-m", "drills", *args_list[1:]])
    parser = _parser()
    # `cell sandbox exec SERVICE [flags] -- COMMAND ...`: what follows `--` is the command.
    command: list[str] = []
    if args_list[:1] == ["sandbox"] and "--" in args_list:
        split = args_list.index("--")
        args_list, command = args_list[:split], args_list[split + 1 :]
    args = parser.parse_args(args_list)
    args.argv = command
    if args.command == "run":
        return _run(args)
    if args.command == "setup":
        return _setup_users()
    if args.command == "sandbox":
        return _sandbox(args)
    if args.command == "docs":
        from cell import _osgrants

        if args.write is None:
            sys.stdout.write(render_markdown() + "\n" + _osgrants.render_markdown())
        else:
            text = splice_into(args.write.read_text())
            args.write.write_text(_osgrants.splice_into(text))
        return 0
    if args.command == "audit":
        from cell.audit import run_audit_command

        if getattr(args, "state_dir", None) is None:
            args.state_dir = Path(Settings().state_dir)
        return run_audit_command(args)
    if args.command == "user":
        from cell.approval import run_user_command

        if getattr(args, "state_dir", None) is None:
            args.state_dir = Path(Settings().state_dir)
        return run_user_command(args)
    if args.command == "certs":
        from cell._certs import run_certs_command

        # `init --web --config FILE` takes the state directory from the file, unless given.
        if getattr(args, "state_dir", None) is None and getattr(args, "config", None) is None:
            args.state_dir = Path(Settings().state_dir)
        return run_certs_command(args)
    parser.error(f"unknown command {args.command}")
    return 2


def _settings(args: argparse.Namespace, command: str) -> Settings | None:
    overrides = {key: getattr(args, key) for key in _RUN_FLAGS}
    overrides["sim"] = bool(args.sim)
    overrides["security_confine"] = getattr(args, "security_confine", None)
    try:
        return load_settings(args.config, overrides)
    except ConfigError as err:
        print(f"cell {command}: {err}", file=sys.stderr)
        return None


def _setup_users() -> int:
    from cell._serviceusers import ServiceUsersError, service_users, setup_users

    try:
        made = setup_users()
    except ServiceUsersError as err:
        print(f"cell setup users: {err}", file=sys.stderr)
        return 2
    for name, (uid, _gid) in service_users().items():
        print(f"{name}: uid {uid}" + (" (created)" if uid in _uids(made) else ""))
    return 0


def _uids(users: list[str]) -> set[int]:
    import pwd

    return {pwd.getpwnam(user).pw_uid for user in users}


def _sandbox(args: argparse.Namespace) -> int:
    from cell._sandboxcli import exec_confined, show

    settings = _settings(args, "sandbox")
    if settings is None:
        return 2
    if args.action == "show":
        sys.stdout.write(show(settings))
        return 0
    argv = args.argv
    if not args.service or not argv:
        print("cell sandbox exec: usage: cell sandbox exec SERVICE -- COMMAND [ARG ...]")
        return 2
    return exec_confined(args.service, settings, argv)


def _run(args: argparse.Namespace) -> int:
    settings = _settings(args, "run")
    if settings is None:
        return 2
    if not settings.sim and args.config is None:
        print(
            "cell run: outside --sim a config file is required (--config FILE); "
            "see deploy/cell.example.toml",
            file=sys.stderr,
        )
        return 2
    from cell._launcher_run import run_cell

    return run_cell(settings)


if __name__ == "__main__":
    raise SystemExit(main())
