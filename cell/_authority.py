"""The authority table: which service holds which capability, from whom. The launcher obeys it.

This is the one place that says who may do what (DESIGN §2). `docs/architecture.md` is
generated from it, and a test checks the two agree.
"""

from __future__ import annotations

from dataclasses import dataclass

LAUNCHER = "launcher"


@dataclass(frozen=True, slots=True)
class Grant:
    """One capability a service receives: the field name and the service that serves it.

    A `late` grant does not order the start: its holder starts before the issuer and gets the
    capability once the issuer is up (until then it reads as revoked, so the holder fails
    closed). It lets a service hold a capability of one that itself depends on it.

    A `sim_only` grant exists only when the cell runs `--sim`: outside it the launcher leaves the
    field unset, so the holder cannot even ask for it.
    """

    capability: str
    issuer: str
    late: bool = False
    sim_only: bool = False

    def in_force(self, sim: bool) -> bool:
        """Whether the launcher hands this grant over in a cell that is (not) simulated."""
        return sim or not self.sim_only


@dataclass(frozen=True, slots=True)
class ServiceSpec:
    """One row: a service process, what it holds, what it serves, what network it may touch."""

    name: str
    module: str
    holds: tuple[Grant, ...]
    serves: tuple[str, ...]
    network: str
    purpose: str

    @property
    def depends_on(self) -> frozenset[str]:
        """The services whose capabilities this one needs before it can start."""
        return frozenset(g.issuer for g in self.holds if g.issuer != LAUNCHER and not g.late)


def _g(capability: str, issuer: str, *, late: bool = False, sim_only: bool = False) -> Grant:
    return Grant(capability, issuer, late, sim_only)


AUDIT = "cell.audit"
PLC = "gateways.plc"
CANOPEN = "gateways.canopen"
APPROVAL = "cell.approval"
JOBS = "jobs"
ALARMS = "alarms"
MES = "gateways.mes"
WEB = "web"

# `supervisorEvents` (served by alarms) is held by the launcher alone, like the minters: it is
# how service restarts and ledger-verify failures become alarms.
#
# Capabilities minted per holder (`MINTED`): the issuer serves a minter, which only the launcher
# holds, and the launcher asks it for a capability bound to each holder's name. So the writer of
# `auditWriter` carries its holder's name, and `jobOrders`, `approvalRequests`, `approvalDesk`,
# `alarmActions` and `stop` know which service relays each call from the grant, never from the
# caller's `Actor.service` (DESIGN §2: the service that acts resolves who asks). That is why such
# a grant's issuer serves the minter, not the capability itself.
MINTED: dict[str, str] = {
    "auditWriter": "auditMinter",
    "jobOrders": "jobOrdersMinter",
    "approvalRequests": "approvalRequestsMinter",
    "approvalDesk": "approvalDeskMinter",
    "alarmActions": "alarmActionsMinter",
    "stop": "stopMinter",
}
# What the launcher serves itself, to the holders of the table. `drillBench` runs the drill runner
# (`python -m drills run`) as the launcher's child: the runner injects faults through the mock
# PLC and may kill services, which no service may do, so the web console only gets to ask for a
# run of library drills by name (DESIGN §10: no endpoint that runs scripts). `--sim` only.
LAUNCHER_SERVES: tuple[str, ...] = ("drillBench",)

AUTHORITY: tuple[ServiceSpec, ...] = (
    ServiceSpec(
        name=AUDIT,
        module="cell.audit",
        holds=(),
        serves=("auditMinter", "auditReader"),
        network="none",
        purpose="the ledger file; one writer",
    ),
    ServiceSpec(
        name=PLC,
        module="gateways.plc",
        holds=(_g("auditWriter", AUDIT),),
        serves=("safetyState", "cellStatus", "cellCommand", "stopMinter"),
        network="to the PLC only",
        purpose="the only connection to the PLC",
    ),
    ServiceSpec(
        name=CANOPEN,
        module="gateways.canopen",
        # Every drive command is checked against the safety state and the cell's motion at
        # execution, as the PLC gateway checks its own.
        holds=(_g("safetyState", PLC), _g("cellStatus", PLC), _g("auditWriter", AUDIT)),
        serves=("driveStatus", "driveCommand"),
        network="CAN only",
        purpose="the only connection to the CAN bus (CiA 402 drives)",
    ),
    ServiceSpec(
        name=APPROVAL,
        module="cell.approval",
        holds=(
            _g("cellCommand", PLC),
            _g("driveCommand", CANOPEN),
            _g("safetyState", PLC),
            _g("cellStatus", PLC),
            _g("driveStatus", CANOPEN),
            # Latched alarms hold the cell (DESIGN §7). Late: alarms holds identity from here.
            _g("alarmView", ALARMS, late=True),
            _g("auditWriter", AUDIT),
        ),
        serves=(
            "approvalDeskMinter",
            "approvalRequestsMinter",
            "identity",
            "userAdmin",
            "certificateSessions",
        ),
        network="none",
        purpose="operator approval, identity store, mints cycle leases",
    ),
    ServiceSpec(
        name=JOBS,
        module="jobs",
        holds=(
            _g("approvalRequests", APPROVAL),
            _g("cellStatus", PLC),
            _g("safetyState", PLC),
            # A drive that faults during a cycle stops it and suspends the job.
            _g("driveStatus", CANOPEN),
            _g("stop", PLC),
            # The person behind a job call comes from their identity session, which jobs
            # resolves itself (DESIGN §2); the caller's name for them is not believed.
            _g("identity", APPROVAL),
            _g("auditWriter", AUDIT),
        ),
        serves=("jobOrdersMinter", "jobResults"),
        network="none",
        purpose="job store and sequencer",
    ),
    ServiceSpec(
        name=ALARMS,
        module="alarms",
        holds=(
            _g("safetyState", PLC),
            _g("cellStatus", PLC),
            _g("driveStatus", CANOPEN),
            _g("identity", APPROVAL),
            _g("auditWriter", AUDIT),
        ),
        serves=("alarmView", "alarmActionsMinter", "supervisorEvents"),
        network="none",
        purpose="ISA-18.2 alarm engine and journal",
    ),
    ServiceSpec(
        name=MES,
        module="gateways.mes",
        holds=(
            _g("jobOrders", JOBS),
            _g("jobResults", JOBS),
            _g("cellStatus", PLC),
            _g("safetyState", PLC),
            _g("driveStatus", CANOPEN),
            _g("alarmView", ALARMS),
            # An OPC UA Acknowledge, relayed with the caller's identity session (alarms checks it).
            _g("alarmActions", ALARMS),
            _g("stop", PLC),
            # OPC UA user names and passwords are checked by the identity service, never here.
            _g("identity", APPROVAL),
            # An X.509 user verified here gets an identity session (never as an account, never
            # beyond mes or viewer), so jobs resolves the person as for a password user.
            _g("certificateSessions", APPROVAL),
            _g("auditWriter", AUDIT),
        ),
        serves=(),
        network="plant network (OPC UA server)",
        purpose="OPC UA server for the MES",
    ),
    ServiceSpec(
        name=WEB,
        module="web",
        holds=(
            _g("approvalDesk", APPROVAL),
            _g("jobOrders", JOBS),
            _g("cellStatus", PLC),
            _g("safetyState", PLC),
            _g("driveStatus", CANOPEN),
            _g("alarmView", ALARMS),
            _g("alarmActions", ALARMS),
            _g("stop", PLC),
            _g("auditReader", AUDIT),
            _g("identity", APPROVAL),
            _g("userAdmin", APPROVAL),
            _g("auditWriter", AUDIT),
            # The drills page: library drills by name, run by the launcher, in --sim only.
            _g("drillBench", LAUNCHER, sim_only=True),
        ),
        serves=(),
        network="operator network (HTTP)",
        purpose="operator console and HTTP API",
    ),
)

# Physical authority: the capabilities that move something. No service that interprets outside
# input (web pages, MES requests, job logic) may hold one; a test checks the table against this.
PHYSICAL_CAPABILITIES = frozenset({"cellCommand", "driveCommand"})
INTERPRETING_SERVICES = frozenset({JOBS, MES, WEB, ALARMS})


def served_as(capability: str) -> str:
    """What the issuer of a granted capability serves: its minter when it is minted per holder."""
    return MINTED.get(capability, capability)


def relayed_by(holder: str) -> frozenset[str]:
    """The services that `holder` relays requests for: those holding a capability it issues.

    The jobs service asks for approval on behalf of the web and the MES gateway (which hold its
    JobOrders); it may name them as a request's service, and no other."""
    return frozenset(s.name for s in AUTHORITY for g in s.holds if g.issuer == holder)


def service(name: str) -> ServiceSpec:
    """The row for one service."""
    for spec in AUTHORITY:
        if spec.name == name:
            return spec
    raise KeyError(f"no service {name!r} in the authority table")


def start_order() -> tuple[ServiceSpec, ...]:
    """The rows in an order where every issuer starts before its holders."""
    done: list[ServiceSpec] = []
    names: set[str] = set()
    pending = list(AUTHORITY)
    while pending:
        ready = [s for s in pending if s.depends_on <= names]
        if not ready:
            raise ValueError(
                "the authority table has a cycle: " + ", ".join(s.name for s in pending)
            )
        for spec in ready:
            done.append(spec)
            names.add(spec.name)
            pending.remove(spec)
    return tuple(done)


def render_markdown() -> str:
    """The authority table as Markdown, for docs/architecture.md."""
    lines = [
        "| service (process) | module | holds (capability ← issuer) | serves | network |",
        "|---|---|---|---|---|",
    ]
    for spec in start_order():
        holds = (
            ", ".join(
                f"`{g.capability}` ← {g.issuer}"
                + (" (late)" if g.late else "")
                + (" (`--sim` only)" if g.sim_only else "")
                for g in spec.holds
            )
            or "—"
        )
        serves = ", ".join(f"`{c}`" for c in spec.serves) or "—"
        lines.append(
            f"| `{spec.name}` ({spec.purpose}) | `{spec.module}` | {holds} | {serves} | "
            f"{spec.network} |"
        )
    return "\n".join(lines) + "\n"


DOC_BEGIN = "<!-- authority table: generated by `cell docs authority --write`; do not edit -->"
DOC_END = "<!-- end of generated authority table -->"


def splice_into(document: str) -> str:
    """Replace the generated section of a Markdown document with the table as built."""
    return splice_section(document, DOC_BEGIN, DOC_END, render_markdown(), "authority")


def splice_section(document: str, begin: str, end: str, body: str, what: str) -> str:
    """Replace what stands between the markers `begin` and `end` of a document with `body`."""
    head, sep, rest = document.partition(begin)
    if not sep:
        raise ValueError(f"the document has no generated {what} section")
    _, sep, tail = rest.partition(end)
    if not sep:
        raise ValueError(f"the generated {what} section is not closed")
    return f"{head}{begin}\n{body}{end}{tail}"
