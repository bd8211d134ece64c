"""`cell sandbox show` and `cell sandbox exec`: what each service may reach, and a way to try it.

`show` prints, per service, the user it runs as, the TCP ports it may bind and connect to, the
folders it may read and write, and what this kernel enforces. `exec SERVICE -- COMMAND` confines
itself exactly as SERVICE does at start (the same function, the same settings as `cell run`
would give it) and then executes COMMAND, so an integrator can try what a service can reach:

    cell sandbox exec web -- python3 -c \
        'import socket; socket.create_connection(("127.0.0.1", 5020))'
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import tempfile
from pathlib import Path

from cell import _landlock as landlock
from cell import _seccomp as seccomp
from cell._authority import AUTHORITY
from cell._config import Settings
from cell._sandbox import UnconfinedRefused, confine, service_grants, settings_for
from cell._serviceusers import ServiceLaunch, prepare_launch, service_users


def _user_line(user: str) -> str:
    import pwd

    if os.geteuid() != 0:
        return f"shared: {pwd.getpwuid(os.geteuid()).pw_name} (not root: one uid for all)"
    try:
        return f"{user} (uid {pwd.getpwnam(user).pw_uid})"
    except KeyError:
        return f"root, every capability dropped ({user} does not exist: run `cell setup users`)"


def show(settings: Settings) -> str:
    """The OS grants of every service under these settings, as text."""
    abi = landlock.abi_version()
    lines = [
        f"Landlock ABI in force: {abi or 'none (this kernel has no Landlock)'}"
        + ("" if abi >= 6 else " — not everything below is enforced"),
        f"seccomp filter: {'yes' if seccomp.supported() else 'no (built for x86_64 only)'}",
        "",
    ]
    for spec in AUTHORITY:
        grants = service_grants(spec.name, settings_for(spec.name, settings), spec.module)
        lines += [
            f"{spec.name}",
            f"  user:    {_user_line(grants.user)}",
            f"  bind:    {', '.join(f'tcp/{p}' for p in grants.bind) or 'nothing'}",
            f"  connect: {', '.join(f'tcp/{p}' for p in grants.connect) or 'nothing'}",
            f"  write:   {', '.join(str(p) for p in grants.write) or 'nothing'}",
            "  read:    code and Python, read-only: "
            + ", ".join(str(p) for p in grants.read)
            + "; system libraries and a few /etc files",
            "  signals: only within its own sandbox"
            if abi >= 6
            else "  signals: NOT scoped (Landlock ABI < 6)",
            "",
        ]
    return "\n".join(lines)


def exec_confined(name: str, settings: Settings, argv: list[str]) -> int:
    """Run `argv` confined as service `name`; returns its exit status (or why it could not).

    As root with the service users in place, the command runs as the service's user, in a
    mount namespace of its own with the service's state folders bound under a folder of its
    own, handed the interpreter and the code as descriptors: exactly how the launcher starts
    the service (`cell._serviceusers`). `CELL_STATE_DIR` tells the command where its state is.
    """
    spec = next((s for s in AUTHORITY if s.name == name), None)
    if spec is None:
        names = ", ".join(s.name for s in AUTHORITY)
        print(f"cell sandbox exec: no service {name!r}; one of {names}", file=sys.stderr)
        return 2
    handed = settings_for(name, settings)
    users = service_users() if os.geteuid() == 0 else {}
    if name not in users:
        return _run_confined(name, spec.module, handed, argv, {}, None)
    run_dir = Path(
        tempfile.mkdtemp(prefix="cell-sandbox-", dir="/run" if os.access("/run", os.W_OK) else None)
    )
    try:
        os.chmod(run_dir, 0o711)
        folder = run_dir / name
        folder.mkdir(mode=0o700)
        uid, gid = users[name]
        launch = prepare_launch(name, spec.module, handed, folder, uid, gid)
        try:
            if os.path.realpath(argv[0]) == os.path.realpath(sys.executable):
                argv = [launch.argv[0], *argv[1:]]
            return _run_confined(name, spec.module, launch.settings, argv, launch.env, launch)
        finally:
            launch.close()
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _run_confined(
    name: str,
    module: str,
    settings: Settings,
    argv: list[str],
    env: dict[str, str],
    launch: ServiceLaunch | None,
) -> int:
    """Fork; the child confines itself (becoming the service's user first) and executes."""
    pid = os.fork()
    if pid == 0:
        try:
            real = settings
            if launch is not None:
                # The ruleset opens the real folders as root; the command sees the bound view.
                real = dataclasses.replace(settings, state_dir=str(launch.real_state))
                for fd in launch.fds:
                    os.set_inheritable(fd, True)
            confine(name, real, module=module, become=launch.enter if launch else None)
            os.environ.update(env)
            os.environ["CELL_STATE_DIR"] = settings.state_dir
            if launch is not None:
                tmp = launch.env["HOME"] + "/tmp"
                os.environ["TMPDIR"] = os.environ["SQLITE_TMPDIR"] = tmp
            os.execvpe(argv[0], argv, os.environ)
        except UnconfinedRefused as err:
            print(f"cell sandbox exec: {err}", file=sys.stderr)
            os._exit(2)
        except OSError as err:
            print(f"cell sandbox exec: cannot run {argv[0]}: {err}", file=sys.stderr)
            os._exit(126)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)
