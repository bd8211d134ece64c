"""One Unix user per service when the launcher runs as root, and how each reaches its files.

`cell setup users` creates the users of the OS grants table (`cell-audit`, `cell-plc`, ...),
system accounts with no home and no login shell; it is idempotent, and `make setup` runs it as
root. A launcher started as root with those users present runs each service as its own user
(`ServiceLaunch`): the state folders of a service are chowned to it (0700), and its folder in
the run directory (root:<its group>, 0710) holds its settings and its launcher socket.

A service user must reach the interpreter, the code and its own state folder without any
folder on the way being opened up to it. Installed as deploy/ says (/opt, /var/lib, mode 0711
on the way), it reaches them where they are. When it cannot (the interpreter, the virtual
environment, the checkout and the state folder under a home folder of mode 0700, `/root` here
and in CI, or a test's state under /tmp/pytest-of-root), the child the launcher forks makes a
mount namespace of its own before it becomes the service's user and binds each of them under
its run folder (`python/`, `site/`, `code/<package>/`, `state/<sub>/`): real folders on a path
it can walk. Its own Landlock ruleset then narrows what it may touch there.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import dataclasses
import os
import pwd
import shutil
import subprocess
import sys
import sysconfig
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell._config import Settings
from cell._osgrants import OS_GRANTS, os_row
from cell._sandbox import PROJECT_PACKAGES

NOLOGIN = next(
    (p for p in ("/usr/sbin/nologin", "/sbin/nologin", "/bin/false") if Path(p).exists()),
    "/bin/false",
)


class ServiceUsersError(Exception):
    """The service users cannot be created or used; the message says what to do."""


def service_users() -> dict[str, tuple[int, int]]:
    """(uid, gid) of each service's user that exists, by service name."""
    found: dict[str, tuple[int, int]] = {}
    for name, row in OS_GRANTS.items():
        try:
            entry = pwd.getpwnam(row.user)
        except KeyError:
            continue
        found[name] = (entry.pw_uid, entry.pw_gid)
    return found


def runs_as_service_user(name: str) -> bool:
    """Whether this process runs as service `name`'s own user (not root, not a shared uid)."""
    try:
        return pwd.getpwuid(os.geteuid()).pw_name == os_row(name).user != ""
    except KeyError:
        return False


def missing_users() -> list[str]:
    """The service users this machine does not have yet."""
    have = service_users()
    return [row.user for name, row in OS_GRANTS.items() if name not in have]


def setup_users() -> list[str]:
    """Create the missing service users (system accounts, own group, no home, no login)."""
    if os.geteuid() != 0:
        raise ServiceUsersError("creating users needs root: run `sudo cell setup users`")
    useradd = shutil.which("useradd")
    if useradd is None:
        raise ServiceUsersError("useradd is not installed (Debian: apt-get install passwd)")
    made = []
    for name, row in OS_GRANTS.items():
        try:
            pwd.getpwnam(row.user)
            continue
        except KeyError:
            pass
        result = subprocess.run(
            [
                useradd,
                "--system",
                "--user-group",
                "--no-create-home",
                "--home-dir",
                "/nonexistent",
                "--shell",
                NOLOGIN,
                "--comment",
                f"cell supervisor service {name}",
                row.user,
            ],
            capture_output=True,
            text=True,
            check=False,
        )
        if result.returncode != 0:
            raise ServiceUsersError(f"useradd {row.user} failed: {result.stderr.strip()}")
        made.append(row.user)
    return made


def own_state_folders(name: str, settings: Settings) -> list[Path]:
    """The state folders of one service, absolute (not resolved through symbolic links)."""
    state = Path(os.path.abspath(settings.state_dir))
    return [state / sub for sub in os_row(name).state]


def chown_tree(folder: Path, uid: int, gid: int) -> None:
    """Give a service's state folder and all in it to its user (what a command run as root
    left there, `cell certs init` say); the folder itself 0700. Walking a folder its service
    owns takes CAP_DAC_READ_SEARCH (deploy/cell-supervisor.service grants it)."""
    info = os.stat(folder)
    if info.st_uid != uid or info.st_gid != gid or info.st_mode & 0o777 != 0o700:
        os.chmod(folder, 0o700)  # while it is still ours: no CAP_FOWNER needed
        os.chown(folder, uid, gid)
    for root, dirs, files in os.walk(folder):
        for entry in dirs + files:
            path = os.path.join(root, entry)
            if os.lstat(path).st_uid != uid:
                os.lchown(path, uid, gid)


def walkable(path: Path) -> bool:
    """Whether any user may walk down to `path` (every folder up to it has o+x)."""
    for folder in (path, *path.parents):
        try:
            if not os.stat(folder).st_mode & 0o001:
                return False
        except OSError:
            return False
    return True


@dataclass
class ServiceLaunch:
    """How one process of a service is started as its own user; close() after the spawn."""

    argv: list[str]
    env: dict[str, str]
    uid: int
    gid: int
    settings: Settings
    folder: Path
    fds: list[int] = field(default_factory=list)
    # (real state folder, where the service sees it), bind-mounted in its own mount namespace.
    binds: list[tuple[Path, Path]] = field(default_factory=list)
    # The state folder as it is on disk (the settings name where the service sees it).
    real_state: Path = Path()

    def close(self) -> None:
        """Close the launcher's copies of the descriptors handed over."""
        for fd in self.fds:
            os.close(fd)
        self.fds.clear()

    def enter(self) -> None:
        """In the child, before exec: its own mount namespace with its state folders bound
        under its run folder, then its user, then death with the launcher."""
        if self.binds:
            _check(_libc.unshare(_CLONE_NEWNS), "unshare(CLONE_NEWNS)")
            _check(_libc.mount(None, b"/", None, _MS_REC | _MS_PRIVATE, None), "private /")
        for real, seen in self.binds:
            _check(
                _libc.mount(bytes(real), bytes(seen), None, _MS_BIND | _MS_REC, None),
                f"bind {real}",
            )
        os.setgroups([])
        os.setresgid(self.gid, self.gid, self.gid)
        os.setresuid(self.uid, self.uid, self.uid)


_libc = ctypes.CDLL(None, use_errno=True)
_CLONE_NEWNS = 0x00020000
_MS_BIND = 4096
_MS_REC = 16384
_MS_PRIVATE = 1 << 18
_PR_SET_PDEATHSIG = 1


def _check(result: int, what: str) -> None:
    if result != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"{what}: {os.strerror(code)}")


def prepare_launch(
    name: str,
    module: str,
    settings: Settings,
    folder: Path,
    uid: int,
    gid: int,
) -> ServiceLaunch:
    """Lay out service `name`'s folder in the run directory and return the command line,
    environment and binds to spawn it with as `uid`:`gid`.

    When the service's user can walk to the interpreter, the code and the state folder (an
    install under /opt with its state in /var/lib/cell-supervisor), it gets them where they
    are. Otherwise (a checkout, a venv and a Python under /root; a test's state under
    /tmp/pytest-of-root) each is bound under its run folder in a mount namespace of its own:
    real folders on a path it can walk, which is what SQLite (it resolves every path through
    its links) and Starlette's static files (realpath) need."""
    import cell

    project = Path(os.path.abspath(cell.__file__)).parent.parent
    home = Path(os.path.abspath(sys.base_prefix))
    site = Path(sysconfig.get_paths()["purelib"])
    binary = Path(os.path.realpath(sys.executable))
    packages = [
        p
        for p in dict.fromkeys((*PROJECT_PACKAGES, module.split(".")[0], "share"))
        if p and (project / p).exists()
    ]
    pairs = _state_pairs(name, settings)
    state_root = Path(os.path.abspath(settings.state_dir))
    for _sub, real in pairs:
        # Its private temporary folder; once the folder is the service's, root without
        # CAP_DAC_READ_SEARCH cannot look in (the service makes it itself then).
        with contextlib.suppress(PermissionError):
            (real / "tmp").mkdir(mode=0o700, parents=True, exist_ok=True)
        chown_tree(real, uid, gid)
    for view in ("code", "python", "site", "bin", "state"):
        if (folder / view).exists():
            shutil.rmtree(folder / view)
    settings_path = folder / "settings.json"
    tail = ["-m", module, "--host-socket", str(folder / "host.sock"), "--settings"]
    binds: list[tuple[Path, Path]] = []
    if all(walkable(p) for p in (project, home, site, binary.parent, state_root)):
        handed = dataclasses.replace(settings, state_dir=str(state_root))
        argv = [sys.executable, *tail, str(settings_path)]
        env = dict(os.environ)
    else:
        for view, real in (("python", home), ("site", site)):
            binds.append((real, folder / view))
        binds += [(project / p, folder / "code" / p) for p in packages]
        if binary.is_relative_to(home):
            executable = folder / "python" / binary.relative_to(home)
        else:
            binds.append((binary.parent, folder / "bin"))
            executable = folder / "bin" / binary.name
        binds += [(real, folder / "state" / sub) for sub, real in pairs]
        for _real, seen in binds:
            seen.mkdir(mode=0o755, parents=True, exist_ok=True)
        handed = dataclasses.replace(settings, state_dir=str(folder / "state"))
        handed = _seen_through_binds(name, handed, pairs, folder / "state")
        argv = [str(executable), *tail, str(settings_path)]
        env = {
            **{k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "LD_"))},
            "PYTHONHOME": str(folder / "python"),
            "PYTHONPATH": f"{folder / 'code'}:{folder / 'site'}",
            "PYTHONNOUSERSITE": "1",
            "PYTHONDONTWRITEBYTECODE": "1",
            "LD_LIBRARY_PATH": str(folder / "python" / "lib"),
        }
    env["HOME"] = str(Path(handed.state_dir) / os_row(name).state[0])
    descriptor = os.open(settings_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as out:
        out.write(handed.to_json())
    os.chown(settings_path, uid, gid)
    # root:<its group>, 0710: the service passes through to its socket and settings; no other
    # service may enter; the launcher needs no CAP_DAC_OVERRIDE to bind in it.
    os.chown(folder, -1, gid)
    os.chmod(folder, 0o710)
    return ServiceLaunch(argv, env, uid, gid, handed, folder, [], binds, state_root)


def _seen_through_binds(
    name: str, settings: Settings, pairs: list[tuple[str, Path]], view: Path
) -> Settings:
    """A config-given file inside one of the service's own state folders (the console's TLS
    pair of `cell certs init --web`, say), named where the service sees that folder."""
    changes: dict[str, Any] = {}
    for key in os_row(name).read_files:
        value = str(getattr(settings, key, "") or "")
        if not value:
            continue
        path = Path(os.path.abspath(value))
        for sub, real in pairs:
            if path.is_relative_to(real):
                changes[key] = str(view / sub / path.relative_to(real))
    return dataclasses.replace(settings, **changes) if changes else settings


def _state_pairs(name: str, settings: Settings) -> list[tuple[str, Path]]:
    return list(zip(os_row(name).state, own_state_folders(name, settings), strict=True))


def walkable_runtime() -> str:
    """Where a root launcher with service users makes its run folder: somewhere each service
    user can walk to its own folder (systemd's RuntimeDirectory, mode 0711), else /run."""
    for candidate in (os.environ.get("XDG_RUNTIME_DIR"), "/run", "/tmp"):
        if candidate and os.access(candidate, os.W_OK) and walkable(Path(candidate)):
            return candidate
    return "/tmp"


async def spawn_as_user(
    launch: ServiceLaunch, name: str, after: Callable[[], None]
) -> asyncio.subprocess.Process:
    """Start the launch's process (stderr piped for the launcher's log pump); `after` runs in
    the child once it is its user (the launcher's death signal: a change of user clears it)."""

    def child() -> None:
        launch.enter()
        after()

    try:
        return await asyncio.create_subprocess_exec(
            *launch.argv,
            env=launch.env,
            cwd="/",
            pass_fds=launch.fds,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            # Its mount namespace and its user, in the child before it executes Python.
            preexec_fn=child,
        )
    except subprocess.SubprocessError as err:
        where = ", ".join(str(real) for real, _seen in launch.binds)
        raise ServiceUsersError(
            f"cannot start {name} as its user: {err}; its state folder ({where}) is not "
            "reachable by that user and binding it in a private mount namespace failed: put "
            "the state folder where every folder up to it has mode 0711 or more (e.g. "
            "/var/lib/cell-supervisor)"
        ) from err
