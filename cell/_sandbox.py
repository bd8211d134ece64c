"""Each service confines itself before it takes any capability: the kernel, not the code, holds.

`confine(name, settings)` turns the service's row of the OS grants (`cell._osgrants`) into what
the kernel enforces on this process, irreversibly, in this order:

1. its private temporary folder (TMPDIR, SQLITE_TMPDIR) inside its own state folder;
2. when it runs as root (a launcher as root without service users): every capability dropped,
   but binding a port below 1024 if its row binds one;
3. `PR_SET_NO_NEW_PRIVS`: nothing it executes can gain privileges;
4. a seccomp filter (`cell._seccomp`) denying ptrace, mount, bpf, kexec, raw sockets, ...;
5. a Landlock ruleset (`cell._landlock`): read code and the Python installation, read-write
   its own state folders, bind and connect only its ports, signals and abstract unix sockets
   only within its own sandbox.

What the kernel cannot enforce (no Landlock, an ABI too old for ports or scopes, no seccomp
filter for this architecture) is named in one warning. Outside `--sim` the service then refuses
to start unless `[security] allow_unconfined = true`.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from cell import _landlock as landlock
from cell import _seccomp as seccomp
from cell._config import Settings
from cell._osgrants import os_row

log = logging.getLogger(__name__)

_PR_SET_NO_NEW_PRIVS = 38
_PR_CAPBSET_DROP = 24
_PR_CAP_AMBIENT = 47
_PR_CAP_AMBIENT_CLEAR_ALL = 4
_CAP_NET_BIND_SERVICE = 10
_SYS_CAPSET = 126  # x86_64; capset is only called when running as root

# The project's packages, all readable by every service (a service imports `cell` and its own).
PROJECT_PACKAGES = ("cell", "gateways", "jobs", "alarms", "mockplc", "web")
# System files a Python service reads at run time: name service, time zones, TLS roots, MIME
# types (the console's static files). Not /etc as a whole: the cell's config may live there.
_ETC_FILES = (
    "ld.so.cache",
    "ld.so.conf",
    "ld.so.conf.d",
    "localtime",
    "timezone",
    "hosts",
    "host.conf",
    "resolv.conf",
    "nsswitch.conf",
    "gai.conf",
    "services",
    "protocols",
    "passwd",
    "group",
    "mime.types",
    "ssl",
    "ca-certificates",
    "pki",
    "crypto-policies",
)
_SYSTEM_DIRS = ("/usr", "/lib", "/lib64", "/lib32", "/bin", "/sbin", "/sys/devices/system/cpu")
_DEVICES = ("/dev/null", "/dev/zero", "/dev/urandom", "/dev/random")


class UnconfinedRefused(Exception):
    """Outside --sim, a service the kernel cannot confine refuses to start."""


@dataclass(frozen=True, slots=True)
class ServiceGrants:
    """One service's OS grants resolved against the settings: the exact ports and paths."""

    service: str
    user: str
    bind: tuple[int, ...]
    connect: tuple[int, ...]
    read: tuple[Path, ...]
    write: tuple[Path, ...]


@dataclass
class Confinement:
    """What the kernel enforces on this process, for the log, the status and `sandbox show`."""

    service: str
    abi: int
    enforced: list[str] = field(default_factory=list)
    not_enforced: list[str] = field(default_factory=list)
    uid: int = 0

    @property
    def state(self) -> str:
        """The word the console shows: confined, partly confined or unconfined."""
        if self.not_enforced and not self.enforced:
            return "unconfined"
        if not self.not_enforced:
            return "confined"
        return "partly confined" if self.enforced else "unconfined"

    def as_dict(self) -> dict[str, object]:
        """For JSON: the status route and the service's ready line."""
        return {
            "state": self.state,
            "landlock_abi": self.abi,
            "enforced": list(self.enforced),
            "not_enforced": list(self.not_enforced),
            "uid": self.uid,
        }


def plc_port(settings: Settings) -> int:
    """The TCP port of the PLC link: Modbus's, or the OPC UA endpoint's."""
    if settings.plc_protocol != "opcua":
        return settings.plc_port
    if settings.plc_opcua_endpoint:
        return urlsplit(settings.plc_opcua_endpoint).port or 4840
    return settings.mockplc_opcua_port


def can_port(settings: Settings) -> int:
    """The TCP port of the CAN link: the socketcand server's (in --sim the mock's); 0 for a
    socketcan interface, which is no TCP at all."""
    if settings.canopen_interface != "socketcand":
        return 0
    return settings.mockplc_can_port if settings.sim else settings.canopen_port


def code_paths(module: str = "", state_dir: str = "") -> list[Path]:
    """The project's package folders (and the running module's own), the NodeSets, Python and
    the import path's folders, but never the working folder or a folder above the state."""
    import cell

    # Absolute, not resolved: a service run as its own user reaches its code through links to
    # descriptors (`cell._serviceusers`), whose targets it may not be able to walk to.
    root = Path(os.path.abspath(cell.__file__)).parent.parent
    paths = [root / name for name in PROJECT_PACKAGES]
    top = module.split(".", 1)[0]
    if top and top not in PROJECT_PACKAGES:
        paths.append(root / top)
    paths.append(root / "share")
    for prefix in (sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix):
        paths.append(Path(os.path.abspath(prefix)))
    if sys.executable:  # "" would make realpath the working folder
        paths.append(Path(os.path.realpath(sys.executable)).parent)
    state = os.path.abspath(state_dir) if state_dir else ""
    for entry in sys.path:
        folder = os.path.abspath(entry) if entry else ""
        if not folder or folder == os.getcwd() or not os.path.isdir(folder):
            continue
        if state and (state + os.sep).startswith(folder.rstrip(os.sep) + os.sep):
            continue  # it would open the state folder, all services' files, to reading
        paths.append(Path(folder))
    return _distinct(paths)


def system_paths() -> list[Path]:
    """The system folders and files a Python process reads (libraries, name service, TLS)."""
    return [Path(p) for p in _SYSTEM_DIRS] + [Path("/etc") / name for name in _ETC_FILES]


def service_grants(name: str, settings: Settings, module: str = "") -> ServiceGrants:
    """The OS grants of service `name` under these settings."""
    row = os_row(name)
    state = Path(os.path.abspath(settings.state_dir))
    binds = tuple(sorted({int(getattr(settings, key)) for key in row.bind}))
    peers = {"plc": plc_port(settings), "can": can_port(settings)}
    connects = tuple(sorted({port for peer in row.connect if (port := peers[peer])}))
    extra = [Path(str(getattr(settings, key, ""))) for key in row.read_files]
    reads = code_paths(module or name, settings.state_dir) + [
        Path(os.path.abspath(p)) for p in extra if str(p) not in ("", ".")
    ]
    return ServiceGrants(
        service=name,
        user=row.user,
        bind=binds,
        connect=connects,
        read=tuple(_distinct(reads)),
        write=tuple(state / sub for sub in row.state),
    )


def settings_for(name: str, settings: Settings) -> Settings:
    """The settings one service is given: the PLC's address and credentials only to the PLC
    gateway, the CAN bus's only to the CANopen gateway; the mock PLC's to nobody (the launcher
    runs it)."""
    plc_hidden = dataclasses.replace(
        settings,
        plc_host="",
        plc_port=0,
        plc_unit=0,
        plc_opcua_endpoint="",
        plc_opcua_user_file="",
        plc_opcua_policy="",
        plc_opcua_security="",
        mockplc_control="",
        mockplc_opcua_port=0,
        mockplc_opcua_security="",
    )
    if name == "gateways.canopen":
        return plc_hidden
    can_hidden = dataclasses.replace(
        settings if name == "gateways.plc" else plc_hidden,
        canopen_host="",
        canopen_port=0,
        canopen_channel="",
        mockplc_can_port=0,
    )
    if name == "gateways.plc":
        return dataclasses.replace(can_hidden, mockplc_control="")
    return can_hidden


def ensure_state_folders(settings: Settings) -> list[Path]:
    """Create every service's own state folders (0700) that are missing; the launcher does
    this before it starts anyone, since a confined service cannot make its parent folders."""
    made: list[Path] = []
    state = Path(os.path.abspath(settings.state_dir))
    state.mkdir(parents=True, exist_ok=True)
    for name in _table_names():
        for folder in service_grants(name, settings).write:
            # A folder between the state folder and a service's own (opcua/ holding the MES's
            # pki/ and the PLC link's plc-pki/) lets each pass to its own, and no more: 0711.
            for between in reversed(folder.relative_to(state).parents[:-1]):
                middle = state / between
                middle.mkdir(mode=0o711, exist_ok=True)
                middle.chmod(0o711)
            folder.mkdir(mode=0o700, exist_ok=True)
            made.append(folder)
    return made


def _table_names() -> list[str]:
    from cell._osgrants import OS_GRANTS

    return list(OS_GRANTS)


def confine(
    name: str,
    settings: Settings,
    *,
    module: str = "",
    abi: int | None = None,
    become: Callable[[], None] | None = None,
) -> Confinement:
    """Confine this process as service `name`; raises UnconfinedRefused outside --sim when the
    kernel cannot enforce all of it and `[security] allow_unconfined` is not set.

    `become` (as root: switch to the service's user) runs once the ruleset's paths are opened,
    before anything is enforced: `cell sandbox exec` opens them as root, where they are all
    reachable, then becomes the service's user, as the launcher's services are."""
    abi = landlock.abi_version() if abi is None else abi
    grants = service_grants(name, settings, module)
    report = Confinement(service=name, abi=abi, uid=os.geteuid())
    if not settings.security_confine and settings.sim:
        if become is not None:
            become()
            report.uid = os.geteuid()
        report.not_enforced.append("everything: the cell runs --unconfined (sim)")
        log.warning("service %s runs unconfined: --unconfined (sim only)", name)
        return report
    missing = _what_is_missing(abi)
    if missing and not settings.sim and not settings.security_allow_unconfined:
        raise UnconfinedRefused(
            f"this kernel cannot enforce {', '.join(missing)}; the service will not run "
            "unconfined outside --sim unless [security] allow_unconfined = true"
        )
    for folder in grants.write:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    _private_tmp(grants)
    ruleset_fd = _build_ruleset(abi, grants) if abi else None
    if become is not None:
        become()
        report.uid = os.geteuid()
    if os.geteuid() == 0:
        keep = {_CAP_NET_BIND_SERVICE} if any(p < 1024 for p in grants.bind) else set()
        _drop_capabilities(keep)
        report.enforced.append("capabilities dropped")
    _no_new_privs()
    report.enforced.append("no_new_privs")
    if seccomp.supported():
        seccomp.install()
        report.enforced.append("seccomp")
    if ruleset_fd is not None:
        _only_thread(name)
        landlock.restrict(ruleset_fd)
        report.enforced.append(f"landlock ABI {abi} (files)")
        if abi >= 4:
            report.enforced.append("landlock TCP bind/connect")
        if abi >= 6:
            report.enforced.append("landlock signal and abstract-socket scope")
    report.not_enforced.extend(missing)
    if missing:
        log.warning(
            "service %s runs partly unconfined: this kernel cannot enforce %s",
            name,
            ", ".join(missing),
        )
    return report


def _build_ruleset(abi: int, grants: ServiceGrants) -> int:
    ruleset = landlock.Ruleset(abi)
    ruleset.allow(list(grants.read) + system_paths(), landlock.READ)
    ruleset.allow([Path(p) for p in _DEVICES], landlock.DEVICE)
    ruleset.allow([Path(f"/proc/{os.getpid()}")], landlock.READ)
    ruleset.allow(grants.write, landlock.WRITE)
    ruleset.bind_ports.update(grants.bind)
    ruleset.connect_ports.update(grants.connect)
    return ruleset.build()


def _what_is_missing(abi: int) -> list[str]:
    missing = []
    if abi < 1:
        missing.append("Landlock file rules (reading other services' files)")
    if abi < 4:
        missing.append("Landlock TCP rules (connecting to the PLC, binding ports)")
    if abi < 6:
        missing.append("Landlock scopes (signals to other services)")
    if not seccomp.supported():
        missing.append("the seccomp filter (built for x86_64 only)")
    return missing


def _private_tmp(grants: ServiceGrants) -> None:
    if not grants.write:
        return
    tmp = grants.write[0] / "tmp"
    tmp.mkdir(mode=0o700, exist_ok=True)
    os.environ["TMPDIR"] = str(tmp)
    os.environ["SQLITE_TMPDIR"] = str(tmp)


def _only_thread(name: str) -> None:
    # Landlock restricts the calling thread and what it starts; a thread already running would
    # stay free, so confinement must come first.
    tasks = os.listdir(f"/proc/{os.getpid()}/task")
    if len(tasks) != 1:
        raise RuntimeError(
            f"service {name}: {len(tasks)} threads run before confinement; it must come first"
        )


_libc = ctypes.CDLL(None, use_errno=True)


def _no_new_privs() -> None:
    if _libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"prctl(PR_SET_NO_NEW_PRIVS): {os.strerror(code)}")


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _CapData(ctypes.Structure):
    _fields_ = [
        ("effective", ctypes.c_uint32),
        ("permitted", ctypes.c_uint32),
        ("inheritable", ctypes.c_uint32),
    ]


def _drop_capabilities(keep: set[int]) -> None:
    """Drop every capability but `keep` from the bounding, ambient, and own sets."""
    last = int(Path("/proc/sys/kernel/cap_last_cap").read_text())
    for cap in range(last + 1):
        if cap not in keep:
            _libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0)
    _libc.prctl(_PR_CAP_AMBIENT, _PR_CAP_AMBIENT_CLEAR_ALL, 0, 0, 0)
    mask = sum(1 << cap for cap in keep if cap < 32)
    header = _CapHeader(0x20080522, 0)
    data = (_CapData * 2)(_CapData(mask, mask, 0), _CapData(0, 0, 0))
    if _libc.syscall(_SYS_CAPSET, ctypes.byref(header), data) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"capset: {os.strerror(code)}")


def _distinct(paths: list[Path]) -> list[Path]:
    seen: list[Path] = []
    for path in paths:
        if path not in seen:
            seen.append(path)
    return seen
