"""Each service is confined by the kernel, against a real `cell run --sim` (issue 11).

The probes run under `cell sandbox exec SERVICE`, which confines itself with the same function
and the same settings the service uses at start; the live services' own /proc status shows they
are confined too (NoNewPrivs, a seccomp filter). "It failed" is the kernel's answer (EACCES from
Landlock, EPERM from the signal scope), read in the probe, never the supervisor's word.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell._authority import AUTHORITY
from cell._config import Settings
from cell._sandbox import UnconfinedRefused, confine, settings_for
from tests.cell_flow import ledger, service_pid
from tests.conftest import RunningCell, cell_run_command, free_port, make_sim_settings, start_cell

pytestmark = pytest.mark.timeout(240)

# Runs inside the confinement: tries each thing, prints what the kernel answered.
PROBE = r"""
import errno, json, os, socket, sys
spec = json.loads(sys.argv[1])
out = {}
def attempt(key, action):
    try:
        action()
        out[key] = "ok"
    except OSError as err:
        out[key] = errno.errorcode.get(err.errno, str(err.errno))
def connect(port):
    socket.create_connection(("127.0.0.1", port), timeout=2).close()
def bind(host, port):
    s = socket.socket()
    try:
        s.bind((host, port))
    finally:
        s.close()
attempt("connect_plc", lambda: connect(spec["plc_port"]))
for port in spec["bind"]:
    attempt(f"bind_{port}", lambda: bind("127.0.0.1", port))
attempt("bind_any_own", lambda: bind("0.0.0.0", spec["bind"][0]))
# Its own files where the service sees its state; the others' where they are on disk.
for name, relative in spec["files"].items():
    base = os.environ["CELL_STATE_DIR"] if name in spec["own"] else spec["state"]
    attempt(f"read_{name}", lambda: open(os.path.join(base, relative), "rb").read(1))
attempt("signal_approval", lambda: os.kill(spec["approval_pid"], 0))
print(json.dumps(out))
"""

SERVICE_FILES = {
    "ledger_key": "audit/ledger.key",
    "identity_db": "approval/identity.sqlite3",
    "approvals_db": "approval/approvals.sqlite3",
    "jobs_db": "jobs/jobs.sqlite3",
    "alarms_db": "alarms/journal.sqlite3",
    "web_secret": "web/secret",
}
OWN_FILES = {
    "cell.approval": {"identity_db", "approvals_db"},
    "jobs": {"jobs_db"},
    "alarms": {"alarms_db"},
    "web": {"web_secret"},
    "gateways.mes": set(),
    "gateways.plc": set(),
}
OWN_PORT = {"web": "web_port", "gateways.mes": "opcua_port"}


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    folder: Path = tmp_path_factory.mktemp("sandbox")
    with start_cell(make_sim_settings(folder / "state"), folder / "cell-run.log") as running:
        yield running


def _probe(cell: RunningCell, service: str) -> dict[str, str]:
    settings = cell.settings
    state = Path(settings.state_dir)
    own_port = getattr(settings, OWN_PORT[service]) if service in OWN_PORT else None
    other_port = free_port()
    spec = {
        "plc_port": settings.plc_port,
        "bind": [p for p in (own_port, other_port, 0) if p is not None],
        "files": SERVICE_FILES,
        "own": sorted(OWN_FILES[service]),
        "state": str(state),
        "approval_pid": service_pid(cell, "cell.approval"),
    }
    flags = cell_run_command(settings)[4:]  # what follows `python -m cell run`
    command = [sys.executable, "-m", "cell", "sandbox", "exec", service, *flags]
    command += ["--", sys.executable, "-c", PROBE, json.dumps(spec)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    answers: dict[str, str] = json.loads(result.stdout)
    answers["other_port"] = str(other_port)
    return answers


@pytest.mark.parametrize("service", ["web", "gateways.mes", "jobs", "alarms", "cell.approval"])
def test_an_interpreting_service_reaches_nothing_but_its_own(
    cell: RunningCell, service: str
) -> None:
    answers = _probe(cell, service)
    print(service, answers)
    # The mock PLC's Modbus port is open, so only the sandbox can make this fail.
    assert answers["connect_plc"] == "EACCES"
    for name in SERVICE_FILES:
        expected = "ok" if name in OWN_FILES[service] else "EACCES"
        assert answers[f"read_{name}"] == expected, (name, answers)
    assert answers[f"bind_{answers['other_port']}"] == "EACCES"
    assert answers["bind_0"] == "EACCES"
    if service in OWN_PORT:
        # Allowed by the sandbox; the live service holds it, so the kernel says "in use".
        own = getattr(cell.settings, OWN_PORT[service])
        assert answers[f"bind_{own}"] == "EADDRINUSE"
    else:
        assert answers["bind_any_own"] == "EACCES"
    assert answers["signal_approval"] == "EPERM"


def test_the_plc_gateway_reaches_the_plc_and_nothing_else(cell: RunningCell) -> None:
    answers = _probe(cell, "gateways.plc")
    print(answers)
    assert answers["connect_plc"] == "ok"
    for name in SERVICE_FILES:
        assert answers[f"read_{name}"] == "EACCES", name
    assert answers[f"bind_{answers['other_port']}"] == "EACCES"
    assert answers["signal_approval"] == "EPERM"


def _status(pid: int) -> dict[str, str]:
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return fields


def test_every_live_service_has_no_new_privileges_and_a_seccomp_filter(cell: RunningCell) -> None:
    services: dict[str, Any] = cell.run_info()["services"]  # type: ignore[assignment]
    assert sorted(services) == sorted(spec.name for spec in AUTHORITY)
    for name, info in services.items():
        status = _status(int(info["pid"]))
        assert status["NoNewPrivs"] == "1", name
        assert status["Seccomp"] == "2", name  # 2: a filter
        if os.geteuid() == 0:
            assert status["CapEff"] == "0" * 16, (name, status["CapEff"])


def test_only_the_plc_gateway_is_told_where_the_plc_is(cell: RunningCell) -> None:
    run_dir = Path(str(cell.run_info()["run_dir"]))
    for name in ("web", "gateways.mes", "jobs", "alarms", "cell.approval", "cell.audit"):
        handed = Settings.from_json((run_dir / name / "settings.json").read_text())
        assert handed.plc_host == "" and handed.plc_port == 0, name
        assert handed.plc_opcua_user_file == "" and handed.mockplc_control == "", name
    plc = Settings.from_json((run_dir / "gateways.plc" / "settings.json").read_text())
    assert plc.plc_port == cell.settings.plc_port


def test_a_process_racing_a_respawn_to_its_socket_is_refused_and_ledgered(
    cell: RunningCell,
) -> None:
    run_dir = Path(str(cell.run_info()["run_dir"]))
    path = run_dir / "cell.approval" / "host.sock"
    old_pid = service_pid(cell, "cell.approval")
    # The intruder connects as fast as it can from the moment the service dies.
    intruder = subprocess.Popen(
        [sys.executable, "-c", _INTRUDER, str(path), "20"],
        stdout=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.3)
    os.kill(old_pid, signal.SIGKILL)
    out, _ = intruder.communicate(timeout=60)
    report = json.loads(out)
    print(report)
    assert report["connected"] >= 1, "the intruder never reached the new socket"
    assert report["served"] == 0, "the launcher spoke Cap'n Proto to the intruder"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        services: Any = cell.run_info()["services"]
        info = services["cell.approval"]
        if info["up"] and info["pid"] != old_pid:
            break
        time.sleep(0.1)
    assert info["up"] and info["pid"] != old_pid
    # The respawned service got its grants: a sim login is checked by it.
    cell.client("op1", "op1-sim").close()
    refused = [e for e in ledger(cell) if e.action == "launcher.socket_refused"]
    assert refused, "the refused connection is not in the ledger"
    assert refused[0].parameters["service"] == "cell.approval"
    assert refused[0].parameters["peer_pid"] == intruder.pid


_INTRUDER = r"""
import json, socket, sys, time
path, seconds = sys.argv[1], float(sys.argv[2])
connected = served = 0
deadline = time.monotonic() + seconds
while time.monotonic() < deadline and not connected:
    s = socket.socket(socket.AF_UNIX)
    try:
        s.connect(path)
    except OSError:
        time.sleep(0.001)
        continue
    connected += 1
    s.settimeout(2)
    try:
        # A refused peer is closed at once; a served one would get the bootstrap's replies.
        s.sendall(b"\0" * 16)
        served += 1 if s.recv(1) else 0
    except OSError:
        pass
    s.close()
print(json.dumps({"connected": connected, "served": served}))
"""


def test_outside_sim_a_kernel_without_landlock_refuses_unless_allowed(tmp_path: Path) -> None:
    settings = Settings(sim=False, state_dir=str(tmp_path / "state"))
    with pytest.raises(UnconfinedRefused, match=r"\[security\] allow_unconfined = true"):
        confine("web", settings, abi=0)
    assert not (tmp_path / "state").exists(), "a refusal must come before anything is done"


_CONFINE_NO_LANDLOCK = r"""
import json, logging, sys
logging.basicConfig(level=logging.WARNING)
from cell._config import Settings
from cell._sandbox import confine
settings = Settings(sim=sys.argv[2] == "sim", state_dir=sys.argv[1],
                    security_allow_unconfined=sys.argv[2] == "allowed")
print(json.dumps(confine("jobs", settings, abi=0).as_dict()))
"""


@pytest.mark.parametrize("mode", ["sim", "allowed"])
def test_without_landlock_sim_or_allowed_goes_on_and_says_what_is_missing(
    tmp_path: Path, mode: str
) -> None:
    result = subprocess.run(
        [sys.executable, "-c", _CONFINE_NO_LANDLOCK, str(tmp_path / "state"), mode],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "partly confined"
    assert any("Landlock file rules" in item for item in report["not_enforced"])
    warnings = [line for line in result.stderr.splitlines() if "unconfined" in line]
    assert len(warnings) == 1 and "Landlock" in warnings[0]


def test_the_seccomp_filter_denies_ptrace_and_raw_sockets(tmp_path: Path) -> None:
    code = r"""
import ctypes, json, socket, sys
from cell._config import Settings
from cell._sandbox import confine
confine("jobs", Settings(sim=True, state_dir=sys.argv[1]))
libc = ctypes.CDLL(None, use_errno=True)
out = {"ptrace": libc.syscall(101, 16, 1, 0, 0) == -1 and ctypes.get_errno()}
for name, family, kind in [("raw", socket.AF_INET, socket.SOCK_RAW),
                           ("packet", socket.AF_PACKET, socket.SOCK_DGRAM),
                           ("tcp", socket.AF_INET, socket.SOCK_STREAM)]:
    try:
        socket.socket(family, kind, socket.IPPROTO_TCP if name == "raw" else 0).close()
        out[name] = "ok"
    except OSError as err:
        out[name] = err.errno
print(json.dumps(out))
"""
    result = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "state")],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out == {"ptrace": 1, "raw": 1, "packet": 1, "tcp": "ok"}  # 1: EPERM


def test_web_and_mes_settings_never_name_the_plc() -> None:
    full = Settings(sim=True, plc_host="10.0.0.5", plc_port=502, plc_opcua_user_file="/etc/u")
    for name in ("web", "gateways.mes"):
        text = settings_for(name, full).to_json()
        assert "10.0.0.5" not in text and "/etc/u" not in text and '"plc_port": 502' not in text
    assert settings_for("gateways.plc", full).plc_host == "10.0.0.5"


def test_sandbox_show_names_every_service_and_its_ports(tmp_path: Path) -> None:
    settings = make_sim_settings(tmp_path / "state")
    flags = cell_run_command(settings)[4:]
    result = subprocess.run(
        [sys.executable, "-m", "cell", "sandbox", "show", *flags],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    text = result.stdout
    assert "Landlock ABI in force" in text
    for name in ("cell.audit", "gateways.plc", "cell.approval", "jobs", "alarms", "web"):
        assert f"\n{name}\n" in text
    plc_block = text.split("\ngateways.plc\n")[1].split("\n\n")[0]
    assert f"connect: tcp/{settings.plc_port}" in plc_block
    web_block = text.split("\nweb\n")[1].split("\n\n")[0]
    assert f"bind:    tcp/{settings.web_port}" in web_block
    assert "connect: nothing" in web_block


@pytest.mark.skipif(os.geteuid() != 0, reason="service users exist only for a launcher run as root")
def test_as_root_every_service_runs_as_its_own_user_and_owns_its_files(cell: RunningCell) -> None:
    import pwd

    from cell._osgrants import OS_GRANTS

    services: dict[str, Any] = cell.run_info()["services"]  # type: ignore[assignment]
    uids = {}
    for name, info in services.items():
        status = _status(int(info["pid"]))
        real, effective, saved, _fs = status["Uid"].split()
        assert real == effective == saved, (name, status["Uid"])
        assert pwd.getpwuid(int(real)).pw_name == OS_GRANTS[name].user, name
        assert status["Groups"] == "", (name, status["Groups"])
        uids[name] = int(real)
    assert len(set(uids.values())) == len(uids), uids
    key = Path(cell.settings.state_dir) / "audit" / "ledger.key"
    info = key.stat()
    assert pwd.getpwuid(info.st_uid).pw_name == "cell-audit"
    assert info.st_mode & 0o777 == 0o600
    identity = Path(cell.settings.state_dir) / "approval" / "identity.sqlite3"
    assert pwd.getpwuid(identity.stat().st_uid).pw_name == "cell-approval"
    assert (identity.parent.stat().st_mode & 0o777) == 0o700


def test_the_console_shows_the_cell_confined(cell: RunningCell) -> None:
    body = cell.status()
    confinement: Any = body["confinement"]
    assert confinement["state"] == "confined", confinement
    assert confinement["landlock_abi"] >= 6
    assert confinement["not_enforced"] == []
    assert confinement["own_user"] is (os.geteuid() == 0)


@pytest.mark.skipif(os.geteuid() != 0, reason="service users exist only for a launcher run as root")
def test_as_root_a_walkable_state_folder_is_handed_over_as_it_is(tmp_path: Path) -> None:
    """A state folder every user may walk to (as /var/lib/cell-supervisor, mode 0711) is where
    each service sees it: no private mount namespace, so no CAP_SYS_ADMIN for the launcher."""
    import tempfile

    state = Path(tempfile.mkdtemp(prefix="cell-walkable-", dir="/tmp")) / "state"
    state.parent.chmod(0o711)
    try:
        with start_cell(make_sim_settings(state), tmp_path / "cell-run.log") as running:
            run_dir = Path(str(running.run_info()["run_dir"]))
            handed = Settings.from_json((run_dir / "jobs" / "settings.json").read_text())
            pid = service_pid(running, "jobs")
            same_namespace = os.readlink(f"/proc/{pid}/ns/mnt") == os.readlink("/proc/self/ns/mnt")
            if _code_walkable():
                # An install as deploy/ has it: everything where it is, no mount namespace.
                assert handed.state_dir == str(state)
                assert same_namespace
            else:
                # A checkout under a closed folder (CI's): code and state bound in its own.
                assert handed.state_dir == str(run_dir / "jobs" / "state")
                assert not same_namespace
            jobs_db = state / "jobs" / "jobs.sqlite3"
            assert jobs_db.stat().st_uid == int(_status(pid)["Uid"].split()[0])
            running.client("op1", "op1-sim").close()
    finally:
        subprocess.run(["rm", "-rf", str(state.parent)], check=False)


def test_architecture_doc_shows_the_os_grants_as_built() -> None:
    from cell import _osgrants

    document = (Path(__file__).parents[2] / "docs" / "architecture.md").read_text()
    assert _osgrants.splice_into(document) == document, "run `make docs`"
    for row in _osgrants.OS_GRANTS.values():
        assert f"`{row.user}`" in document


def _code_walkable() -> bool:
    import sysconfig

    import cell
    from cell._serviceusers import walkable

    folders = [
        Path(cell.__file__).parent,
        Path(sys.base_prefix),
        Path(sysconfig.get_paths()["purelib"]),
        Path(os.path.realpath(sys.executable)).parent,
    ]
    return all(walkable(folder) for folder in folders)
