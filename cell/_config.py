"""Settings for a whole cell: one TOML file, flags on top; `--sim` needs none."""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell._certs import CertificateError, PlcCertificateStore, read_private_text
from cell._config_canopen import check_canopen, drive_nodes
from cell._configerror import ConfigError
from cell._webtls import WebTlsError, WebTlsUnreadable, check_web_tls_files, is_loopback_host

__all__ = ["ConfigError", "drive_nodes"]


@dataclass(frozen=True, slots=True)
class ProgramSpec:
    """One robot program of the cell: its number on the PLC, its name for people, its cycle.

    The cycle time sets how long a cycle lease for it lives (runs x cycle_s x margin + an
    allowance); `stop_at_cycle_end` lets a cycle under way finish when its lease expires, for a
    program that can stop cleanly only between cycles.
    """

    number: int
    name: str
    cycle_s: float
    stop_at_cycle_end: bool = False


# A program that gives no cycle time (and every program of the old `programs = [1, 2]` form).
DEFAULT_CYCLE_S = 60.0
MAX_CYCLE_S = 86_400.0
PROGRAM_NAME_MAX_CHARS = 64
PROGRAM_NUMBER_MAX = 0xFFFF

# The simulated cell's programs, as the mock PLC runs them (mockplc/_cell.py PROGRAMS; the
# supervisor may not import the mock, so tests/cell/test_config.py checks that they agree).
SIM_PROGRAMS: tuple[ProgramSpec, ...] = (
    ProgramSpec(1, "pick-and-place", 1.0),
    ProgramSpec(2, "palletize", 2.0),
    ProgramSpec(3, "machine-tend", 3.0),
    ProgramSpec(4, "inspect", 1.5),
    ProgramSpec(5, "deburr", 5.0),
    # A weld seam is not cut in the middle: a lease that expires lets the seam finish.
    ProgramSpec(6, "long-weld", 30.0, stop_at_cycle_end=True),
)


@dataclass(frozen=True, slots=True)
class Settings:
    """Everything a service needs to know about where it runs. Defaults are the sim defaults."""

    sim: bool = False
    cell_name: str = "Cell1"
    state_dir: str = ".cell-sim"
    web_host: str = "127.0.0.1"
    web_port: int = 8080
    web_tls_in_front: bool = False
    # `[web] tls_cert` and `[web] tls_key`: PEM files the console serves HTTPS with (both or
    # neither; the key readable by its owner only). `cell certs init --web` makes a pair.
    web_tls_cert: str = ""
    web_tls_key: str = ""
    # How long the console's control seat stays with a holder who does nothing.
    web_seat_idle_s: int = 300
    opcua_host: str = "127.0.0.1"
    opcua_port: int = 4840
    # The longest OPC UA session the MES server grants: an abandoned client's session and its
    # subscriptions are dropped after this long.
    opcua_session_timeout_s: int = 60
    plc_protocol: str = "modbus"
    plc_host: str = "127.0.0.1"
    plc_port: int = 5020
    plc_unit: int = 1
    plc_timeout_s: float = 0.3
    # PLC data older than this is not trusted: safety reads DATA_STALE (and commands are refused).
    plc_data_age_limit_ms: int = 200
    poll_period_ms: int = 20
    # `[plc] opcua_endpoint` for protocol "opcua"; "" means the mock's, on plc_host at
    # mockplc_opcua_port (sim only: a real PLC link over OPC UA needs security, not there yet).
    plc_opcua_endpoint: str = ""
    # `[plc] opcua_security`: "none" (the sim's loopback mock only) or "sign_and_encrypt"
    # (required outside --sim: the client certificate of `cell certs init --plc-client` and a
    # PLC certificate trusted in <state_dir>/opcua/plc-pki/trusted).
    plc_opcua_security: str = "none"
    # `[plc] opcua_policy`: "auto" (Aes256_Sha256_RsaPss when the PLC offers it, else
    # Basic256Sha256), "Basic256Sha256" or "Aes256_Sha256_RsaPss"; SignAndEncrypt always.
    plc_opcua_policy: str = "auto"
    # `[plc] opcua_user_file`: a file (mode 0600) with the PLC session's user name on its first
    # line and password on its second; "" for an anonymous session. Only its path is here.
    plc_opcua_user_file: str = ""
    # `[mockplc] opcua_security` (sim): the mock PLC's endpoint offers "none" or only
    # Basic256Sha256 "sign_and_encrypt" with its own certificate.
    mockplc_opcua_security: str = "none"
    mockplc_opcua_port: int = 4841
    # `[mockplc] can_port` (sim): the mock's socketcand-protocol CAN endpoint (socketcand's own
    # port), on which its simulated CiA 402 drives sit; the CANopen gateway connects to it.
    mockplc_can_port: int = 29536
    mockplc_control: str = ""
    mockplc_seed: int = 1
    # `[canopen] interface`: "socketcand" (a socketcand-protocol server over TCP at
    # `canopen_host`:`canopen_port`; in --sim the mock's, at `mockplc_can_port`) or "socketcan"
    # (a Linux CAN interface named `canopen_channel`, on the edge PC itself).
    canopen_interface: str = "socketcand"
    # `[canopen] channel`: the socketcan interface, or the bus name a socketcand server opens.
    canopen_channel: str = "can0"
    canopen_host: str = "127.0.0.1"
    canopen_port: int = 29536
    # `[canopen] nodes`: the CiA 402 drives on the bus, "name=node_id" comma-separated.
    canopen_nodes: str = "conveyor=2,gripper=3"
    # `[canopen] heartbeat_timeout_ms`: a drive whose heartbeat is older is lost (CiA 301
    # consumer heartbeat time; the drives produce every 100 ms).
    canopen_heartbeat_timeout_ms: int = 300
    # `[canopen] data_age_limit_ms`: a consumer's copy of the drive state older than this reads
    # as unknown (the gateway re-sends it four times within it), as safety snapshots are aged.
    canopen_data_age_limit_ms: int = 500
    # `[canopen] sdo_timeout_s`: one SDO request's answer time (canopen retries once).
    canopen_sdo_timeout_s: float = 0.3
    # `[programs]`: the robot programs the cell may run, by number, with names and cycle times.
    programs: tuple[ProgramSpec, ...] = SIM_PROGRAMS
    approval_expiry_s: int = 600
    # `[security] allow_unconfined`: outside --sim, a service the kernel cannot confine (no
    # Landlock, an ABI without TCP or scope rules) refuses to start unless this is true.
    security_allow_unconfined: bool = False
    # `cell run --sim --unconfined` (the simulator only, for benchmarks and diagnosis): the
    # services skip their confinement; the console says "unconfined". Refused outside --sim.
    security_confine: bool = True
    # The `[alarms.overrides."<key>"]` tables of the config file, as JSON, for the alarms service.
    alarm_overrides_json: str = ""
    # The `[mes.certificate_users]` table (SHA-256 thumbprint -> {name, role}), as JSON, for the
    # MES gateway: which X.509 user certificates log in to OPC UA as whom.
    mes_certificate_users_json: str = ""
    # `[sim] jobs_submit_delay_s` (the simulator only, for tests of a slow jobs service): the
    # jobs service waits this long before it stores a submitted job order. Refused outside --sim.
    sim_jobs_submit_delay_s: float = 0.0

    @property
    def state_path(self) -> Path:
        """The folder for databases, keys and logs."""
        return Path(self.state_dir)

    @property
    def log_dir(self) -> Path:
        """One JSON-lines file per service lives here."""
        return self.state_path / "logs"

    def to_json(self) -> str:
        """Serialise for handing to a service process."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Settings:
        """Read what `to_json` wrote."""
        values = json.loads(text)
        if "programs" in values:
            values["programs"] = tuple(ProgramSpec(**spec) for spec in values["programs"])
        return cls(**values)


_KEYS = {f.name: f.type for f in dataclasses.fields(Settings)}
_TOML_SECTIONS = {
    "web": {
        "host": "web_host",
        "port": "web_port",
        "tls_in_front": "web_tls_in_front",
        "tls_cert": "web_tls_cert",
        "tls_key": "web_tls_key",
        "seat_idle_s": "web_seat_idle_s",
    },
    "opcua": {
        "host": "opcua_host",
        "port": "opcua_port",
        "session_timeout_s": "opcua_session_timeout_s",
    },
    "plc": {
        "protocol": "plc_protocol",
        "host": "plc_host",
        "port": "plc_port",
        "unit": "plc_unit",
        "timeout_s": "plc_timeout_s",
        "data_age_limit_ms": "plc_data_age_limit_ms",
        "poll_period_ms": "poll_period_ms",
        "opcua_endpoint": "plc_opcua_endpoint",
        "opcua_security": "plc_opcua_security",
        "opcua_policy": "plc_opcua_policy",
        "opcua_user_file": "plc_opcua_user_file",
    },
    "canopen": {
        "interface": "canopen_interface",
        "channel": "canopen_channel",
        "host": "canopen_host",
        "port": "canopen_port",
        "nodes": "canopen_nodes",
        "heartbeat_timeout_ms": "canopen_heartbeat_timeout_ms",
        "data_age_limit_ms": "canopen_data_age_limit_ms",
        "sdo_timeout_s": "canopen_sdo_timeout_s",
    },
    "security": {"allow_unconfined": "security_allow_unconfined"},
    "sim": {"jobs_submit_delay_s": "sim_jobs_submit_delay_s"},
    "mockplc": {
        "opcua_port": "mockplc_opcua_port",
        "can_port": "mockplc_can_port",
        "control": "mockplc_control",
        "opcua_security": "mockplc_opcua_security",
    },
}


_PYTHON_TYPES: dict[str, type | tuple[type, ...]] = {
    "int": int,
    "float": (int, float),
    "str": str,
    "bool": bool,
}


def _coerce(key: str, value: Any) -> Any:
    kind = _KEYS[key]
    expected = _PYTHON_TYPES.get(str(kind))
    if expected is None:
        raise ConfigError(f"{key}: only the config file sets this")
    if isinstance(value, bool) and kind != "bool":
        raise ConfigError(f"{key}: expected {kind}, got a boolean")
    if not isinstance(value, expected):
        raise ConfigError(f"{key}: expected {kind}, got {type(value).__name__} {value!r}")
    if kind == "float" and isinstance(value, int | float):
        return float(value)
    return value


def load_settings(path: Path | None, overrides: dict[str, Any]) -> Settings:
    """Read the TOML file (if any), apply flag overrides, and check the result."""
    values: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError as err:
            raise ConfigError(f"config file {path} does not exist") from err
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"config file {path} is not valid TOML: {err}") from err
        for top, value in data.items():
            if top == "alarms" and isinstance(value, dict):
                unknown = sorted(set(value) - {"overrides"})
                if unknown or not isinstance(value.get("overrides", {}), dict):
                    raise ConfigError(
                        f'[alarms]: only [alarms.overrides."<key>"] tables, not {unknown}'
                    )
                values["alarm_overrides_json"] = json.dumps(value.get("overrides", {}))
            elif top == "mes" and isinstance(value, dict):
                values["mes_certificate_users_json"] = _certificate_users(value)
            elif top == "programs":
                values["programs"] = _parse_programs(value)
            elif top in _TOML_SECTIONS and isinstance(value, dict):
                for sub, sub_value in value.items():
                    if sub not in _TOML_SECTIONS[top]:
                        raise ConfigError(f"unknown config key [{top}] {sub}")
                    key = _TOML_SECTIONS[top][sub]
                    values[key] = _coerce(key, sub_value)
            elif top in _KEYS and top != "sim":
                values[top] = _coerce(top, value)
            else:
                raise ConfigError(f"unknown config key {top!r}")
    for key, value in overrides.items():
        if value is not None:
            values[key] = _coerce(key, value)
    settings = Settings(**values)
    _check(settings)
    return settings


_PROGRAM_KEYS = ("name", "cycle_s", "stop_at_cycle_end")


def _parse_programs(value: object) -> tuple[ProgramSpec, ...]:
    """`[programs]` (tables by number) or the old `programs = [1, 2]`, checked, by number."""
    if isinstance(value, list):
        return _program_list(value)
    if isinstance(value, dict):
        return _program_table(value)
    raise ConfigError(
        f"programs: expected a [programs] table with a [programs.<number>] table per program "
        f"(or the old form programs = [1, 2, 3]), got {type(value).__name__} {value!r}"
    )


def _program_list(numbers: list[object]) -> tuple[ProgramSpec, ...]:
    """The old form: numbers only; each program is "Program N" with the default cycle time."""
    specs: list[ProgramSpec] = []
    for index, number in enumerate(numbers):
        if not isinstance(number, int) or isinstance(number, bool):
            raise ConfigError(f"programs[{index}]: {number!r} is not a program number")
        if not 1 <= number <= PROGRAM_NUMBER_MAX:
            raise ConfigError(f"programs[{index}]: {number} is outside 1..{PROGRAM_NUMBER_MAX}")
        specs.append(ProgramSpec(number, f"Program {number}", DEFAULT_CYCLE_S))
    return _distinct_programs(specs, "programs")


def _program_table(table: dict[str, Any]) -> tuple[ProgramSpec, ...]:
    default_cycle_s = DEFAULT_CYCLE_S
    if "default_cycle_s" in table:
        default_cycle_s = _cycle_s(table["default_cycle_s"], "[programs] default_cycle_s")
    specs: list[ProgramSpec] = []
    for key, entry in table.items():
        if key == "default_cycle_s":
            continue
        if not isinstance(entry, dict):
            raise ConfigError(
                f"unknown config key [programs] {key}: [programs] holds default_cycle_s and one "
                "[programs.<number>] table per program"
            )
        where = f"[programs.{key}]"
        # Canonical digits only: "01" and "1" would otherwise be two tables for one program.
        if not (key.isascii() and key.isdigit() and key == str(int(key))):
            raise ConfigError(f"{where}: a program's table is named by its number, 1..65535")
        number = int(key)
        if not 1 <= number <= PROGRAM_NUMBER_MAX:
            raise ConfigError(f"{where}: program number {number} is outside 1..65535")
        unknown = [name for name in entry if name not in _PROGRAM_KEYS]
        if unknown:
            raise ConfigError(
                f"unknown config key {where} {unknown[0]}: a program has {', '.join(_PROGRAM_KEYS)}"
            )
        name = _program_name(entry.get("name", f"Program {number}"), f"{where} name")
        cycle_s = default_cycle_s
        if "cycle_s" in entry:
            cycle_s = _cycle_s(entry["cycle_s"], f"{where} cycle_s")
        stop_at_cycle_end = entry.get("stop_at_cycle_end", False)
        if not isinstance(stop_at_cycle_end, bool):
            raise ConfigError(
                f"{where} stop_at_cycle_end: expected true or false, got {stop_at_cycle_end!r}"
            )
        specs.append(ProgramSpec(number, name, cycle_s, stop_at_cycle_end))
    return _distinct_programs(specs, "[programs]")


def _program_name(value: object, where: str) -> str:
    name = value.strip() if isinstance(value, str) else ""
    if not name or len(name) > PROGRAM_NAME_MAX_CHARS or not name.isprintable():
        raise ConfigError(
            f"{where}: {value!r}: a program's name is 1 to {PROGRAM_NAME_MAX_CHARS} printable "
            "characters"
        )
    return name


def _cycle_s(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number of seconds, got {value!r}")
    # `not 0 < value`, not `value <= 0`: TOML's nan compares false to everything.
    if not 0 < value <= MAX_CYCLE_S:
        raise ConfigError(f"{where}: {value!r} s: a cycle time is more than 0 and at most 86400 s")
    return float(value)


def _distinct_programs(specs: list[ProgramSpec], where: str) -> tuple[ProgramSpec, ...]:
    """The programs by number; refuses none at all, a number twice, or a name twice."""
    if not specs:
        raise ConfigError(f"{where}: no program: the cell needs at least one")
    numbers: set[int] = set()
    names: dict[str, int] = {}
    for spec in specs:
        if spec.number in numbers:
            raise ConfigError(f"{where}: program {spec.number} is listed twice")
        numbers.add(spec.number)
        # Told apart by people, so "Weld" and "weld" are one name.
        folded = spec.name.casefold()
        if folded in names:
            raise ConfigError(
                f"[programs.{spec.number}] name {spec.name!r}: program {names[folded]} has "
                "that name already; names must be unique"
            )
        names[folded] = spec.number
    return tuple(sorted(specs, key=lambda spec: spec.number))


_CERT_USER_ROLES = frozenset({"mes", "viewer"})


def _certificate_users(section: dict[str, Any]) -> str:
    """Check `[mes]` (only `[mes.certificate_users]`) and return the table as JSON."""
    unknown = sorted(set(section) - {"certificate_users"})
    table = section.get("certificate_users", {})
    if unknown or not isinstance(table, dict):
        raise ConfigError(f"[mes]: only a [mes.certificate_users] table, not {unknown}")
    users: dict[str, dict[str, str]] = {}
    for key, entry in table.items():
        thumbprint = key.replace(":", "").lower()
        where = f"[mes.certificate_users] {key!r}"
        if len(thumbprint) != 64 or any(c not in "0123456789abcdef" for c in thumbprint):
            raise ConfigError(f"{where}: the key must be a certificate's SHA-256 thumbprint")
        if not isinstance(entry, dict) or set(entry) != {"name", "role"}:
            raise ConfigError(f'{where}: expected {{ name = "...", role = "mes" or "viewer" }}')
        name, role = entry["name"], entry["role"]
        if not isinstance(name, str) or not name.strip() or len(name) > 64:
            raise ConfigError(f"{where}: name must be 1 to 64 characters")
        if role not in _CERT_USER_ROLES:
            raise ConfigError(f"{where}: role {role!r}: a certificate may be mes or viewer only")
        if thumbprint in users:
            raise ConfigError(f"{where}: this thumbprint is listed twice")
        users[thumbprint] = {"name": name.strip(), "role": role}
    return json.dumps(users, sort_keys=True)


def _check(settings: Settings) -> None:
    for name in (
        "web_port",
        "opcua_port",
        "plc_port",
        "mockplc_opcua_port",
        "mockplc_can_port",
        "canopen_port",
    ):
        port = getattr(settings, name)
        if not 0 < port < 65536:
            raise ConfigError(f"{name}: {port} is not a TCP port")
    for name in ("web_host", "opcua_host", "plc_host"):
        if not getattr(settings, name):
            raise ConfigError(f"{name}: a bind or peer address must be given explicitly")
    if settings.plc_protocol not in {"modbus", "opcua"}:
        raise ConfigError(f"plc protocol {settings.plc_protocol!r}: expected modbus or opcua")
    _check_plc_opcua(settings)
    _check_web_tls(settings)
    if not 5 <= settings.opcua_session_timeout_s <= 3600:
        raise ConfigError(
            f"opcua session_timeout_s: {settings.opcua_session_timeout_s} outside 5..3600"
        )
    if not 10 <= settings.web_seat_idle_s <= 86_400:
        raise ConfigError(f"web seat_idle_s: {settings.web_seat_idle_s} outside 10..86400")
    if not 50 <= settings.plc_data_age_limit_ms <= 2000:
        raise ConfigError(
            f"plc data_age_limit_ms: {settings.plc_data_age_limit_ms} outside 50..2000"
        )
    if not settings.security_confine and not settings.sim:
        raise ConfigError("--unconfined is for the simulator only (cell run --sim --unconfined)")
    if settings.sim_jobs_submit_delay_s and not settings.sim:
        raise ConfigError("[sim] jobs_submit_delay_s is for the simulator only (cell run --sim)")
    if not 0 <= settings.sim_jobs_submit_delay_s <= 30:
        raise ConfigError(
            f"[sim] jobs_submit_delay_s: {settings.sim_jobs_submit_delay_s} outside 0..30"
        )
    if not 5 <= settings.poll_period_ms <= 1000:
        raise ConfigError(f"poll_period_ms: {settings.poll_period_ms} outside 5..1000")
    check_canopen(settings)


def _check_web_tls(settings: Settings) -> None:
    """The console's TLS: a usable pair when given, and TLS required off the loopback."""
    try:
        check_web_tls_files(settings.web_tls_cert, settings.web_tls_key)
    except WebTlsUnreadable:
        pass  # the files are the console user's: the web service checks them itself at start
    except WebTlsError as err:
        raise ConfigError(str(err)) from err
    if settings.sim or settings.web_tls_cert or settings.web_tls_in_front:
        return
    if not is_loopback_host(settings.web_host):
        # A password or session cookie never crosses a network in clear.
        raise ConfigError(
            f"[web] host {settings.web_host} is not a loopback address, so the console needs "
            "TLS: set [web] tls_cert and tls_key (`cell certs init --web` makes a pair), or "
            "[web] tls_in_front = true when a reverse proxy terminates TLS in front of it"
        )


OPCUA_SECURITY_MODES = frozenset({"none", "sign_and_encrypt"})
PLC_OPCUA_POLICIES = frozenset({"auto", "Basic256Sha256", "Aes256_Sha256_RsaPss"})


def _check_plc_opcua(settings: Settings) -> None:
    """The OPC UA PLC link's security: required outside --sim, with what it needs in place."""
    for key in ("plc_opcua_security", "mockplc_opcua_security"):
        mode = getattr(settings, key)
        if mode not in OPCUA_SECURITY_MODES:
            raise ConfigError(f"{key}: {mode!r}: expected none or sign_and_encrypt")
    if settings.plc_opcua_policy not in PLC_OPCUA_POLICIES:
        raise ConfigError(
            f"plc opcua_policy {settings.plc_opcua_policy!r}: expected one of "
            f"{', '.join(sorted(PLC_OPCUA_POLICIES))}"
        )
    if settings.plc_opcua_user_file:
        if settings.plc_opcua_security != "sign_and_encrypt":
            raise ConfigError(
                "plc opcua_user_file: a password is sent only over an encrypted session; "
                'set [plc] opcua_security = "sign_and_encrypt"'
            )
        try:
            read_private_text(Path(settings.plc_opcua_user_file), "plc opcua_user_file")
        except CertificateError as err:
            raise ConfigError(str(err)) from err
    if settings.plc_protocol != "opcua" or settings.sim:
        return
    if settings.plc_opcua_security != "sign_and_encrypt":
        # Never an unauthenticated, unencrypted session to a real PLC, and no silent fallback.
        raise ConfigError(
            "plc protocol opcua: outside --sim the PLC link needs OPC UA security: set "
            '[plc] opcua_security = "sign_and_encrypt" (Basic256Sha256 or Aes256_Sha256_RsaPss '
            "SignAndEncrypt with certificates)"
        )
    store = PlcCertificateStore(settings.state_path)
    if not store.has_client_certificate():
        raise ConfigError(
            f"plc opcua_security: no PLC client certificate in {store.own_dir}: run "
            f"`cell certs init --plc-client --state-dir {settings.state_dir}` and make the PLC "
            "trust it"
        )
    if store.trusted_count() == 0:
        raise ConfigError(
            f"plc opcua_security: no trusted PLC certificate in {store.trusted_dir}: get the "
            "PLC's server certificate from its integrator and run `cell certs trust --plc FILE "
            f"--state-dir {settings.state_dir}`"
        )


def default_mockplc_control() -> str:
    """Where `cell mockplc` and the sim launcher find the running mock's control socket."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return str(Path(runtime) / "cell-mockplc.sock")
    return f"/tmp/cell-mockplc-{os.getuid()}/control.sock"
