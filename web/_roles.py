"""Who may call which route: the console's whole authorisation policy, as one table of data.

Deny by default: `create_app` refuses to build an app with a route that has no row here, and a
request whose route has no row is refused anyway. `tests/web/routes.json` is a snapshot of it
(of ROUTE_RULES; the drills page's SIM_ROUTE_RULES exist only in --sim).
"""

from __future__ import annotations

from dataclasses import dataclass

from cell._approvaltypes import Role

# Each level includes the ones below it: admin may do everything, MES may do nothing here.
READERS = frozenset({Role.VIEWER, Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
OPERATORS = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
SUPERVISORS = frozenset({Role.SUPERVISOR, Role.ADMIN})
ADMINS = frozenset({Role.ADMIN})
NOBODY: frozenset[Role] = frozenset()

# The roles that make an account a console account; a session with none of them is refused.
CONSOLE_ROLES = READERS

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


@dataclass(frozen=True, slots=True)
class RouteRule:
    """One route: who may call it, and what the console does when the caller may not."""

    method: str
    path: str
    roles: frozenset[Role]
    # Reachable without a session: only the login page and the login call itself.
    public: bool = False
    # A page for a browser: without a session it redirects to the login page instead of a 401.
    page: bool = False
    # The service the route's own calls go to, named when it is down ("the jobs service is
    # unavailable"); the session check before it names the identity service itself.
    backend: str = ""

    @property
    def mutating(self) -> bool:
        """True when the call changes something, so it needs the CSRF header."""
        return self.method not in SAFE_METHODS

    def allows(self, roles: frozenset[Role]) -> bool:
        """True when a session with these roles may call the route."""
        return self.public or bool(self.roles & roles)


_IDENTITY = "identity"
_JOBS = "jobs"
_APPROVAL = "approval"
_ALARMS = "alarms"
_AUDIT = "audit"
_PLC = "PLC gateway"
_DRILLS = "drill bench"

ROUTE_RULES: tuple[RouteRule, ...] = (
    RouteRule("GET", "/", READERS, page=True),
    RouteRule("GET", "/login", NOBODY, public=True, page=True),
    RouteRule("GET", "/approvals", READERS, page=True),
    RouteRule("GET", "/jobs", READERS, page=True),
    RouteRule("GET", "/alarms", READERS, page=True),
    RouteRule("GET", "/audit", READERS, page=True),
    RouteRule("GET", "/users", ADMINS, page=True),
    RouteRule("POST", "/api/session", NOBODY, public=True, backend=_IDENTITY),
    # User management; the identity service checks the admin's session and role again.
    RouteRule("GET", "/api/users", ADMINS, backend=_IDENTITY),
    RouteRule("POST", "/api/users", ADMINS, backend=_IDENTITY),
    RouteRule("POST", "/api/users/{username}/password", ADMINS, backend=_IDENTITY),
    RouteRule("POST", "/api/users/{username}/disable", ADMINS, backend=_IDENTITY),
    RouteRule("POST", "/api/users/{username}/enable", ADMINS, backend=_IDENTITY),
    RouteRule("PUT", "/api/users/{username}/roles", ADMINS, backend=_IDENTITY),
    RouteRule("GET", "/api/session", READERS, backend=_IDENTITY),
    RouteRule("DELETE", "/api/session", READERS, backend=_IDENTITY),
    RouteRule("GET", "/api/status", READERS),
    RouteRule("GET", "/api/events", READERS),
    # The cell's programs come from the console's own settings: no service behind the route.
    RouteRule("GET", "/api/programs", READERS),
    RouteRule("GET", "/api/jobs", READERS, backend=_JOBS),
    RouteRule("POST", "/api/jobs", OPERATORS, backend=_JOBS),
    RouteRule("GET", "/api/jobs/{job_id}", READERS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/start", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/revoke-start", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/pause", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/resume", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/stop", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/abort", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/cancel", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/jobs/{job_id}/clear", OPERATORS, backend=_JOBS),
    # The console's own cell Stop: every role that may operate, never needing the control seat
    # (a stop is never withheld); it goes to the PLC gateway through the web's stop grant.
    RouteRule("POST", "/api/cell/stop", OPERATORS, backend=_PLC),
    # Only asks: the approval service resets the robot fault once a second person signs.
    RouteRule("POST", "/api/cell/fault-reset", OPERATORS, backend=_JOBS),
    # The drives: read from the console's own mirror (no service behind the read); enable,
    # disable and fault reset only ask, and the approval service acts once a second person signs.
    RouteRule("GET", "/api/drives", READERS),
    RouteRule("POST", "/api/drives/{name}/enable", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/drives/{name}/disable", OPERATORS, backend=_JOBS),
    RouteRule("POST", "/api/drives/{name}/fault-reset", OPERATORS, backend=_JOBS),
    RouteRule("GET", "/api/approvals", READERS, backend=_APPROVAL),
    RouteRule("GET", "/api/approvals/{approval_id}", READERS, backend=_APPROVAL),
    RouteRule("POST", "/api/approvals/{approval_id}/approve", OPERATORS, backend=_APPROVAL),
    RouteRule("POST", "/api/approvals/{approval_id}/reject", OPERATORS, backend=_APPROVAL),
    RouteRule("GET", "/api/leases", READERS, backend=_APPROVAL),
    RouteRule("POST", "/api/leases/{lease_id}/revoke", SUPERVISORS, backend=_APPROVAL),
    # The control seat lives in the console; viewers watch, they never hold it.
    RouteRule("GET", "/api/seat", READERS),
    RouteRule("POST", "/api/seat/take", OPERATORS),
    RouteRule("POST", "/api/seat/take-over", SUPERVISORS),
    RouteRule("POST", "/api/seat/request", OPERATORS),
    RouteRule("POST", "/api/seat/hand-over", OPERATORS),
    RouteRule("POST", "/api/seat/release", OPERATORS),
    # The alarm service checks the role again (ISA-18.2: shelving is for authorised roles).
    RouteRule("GET", "/api/alarms", READERS, backend=_ALARMS),
    RouteRule("GET", "/api/alarms/journal", READERS, backend=_ALARMS),
    RouteRule("GET", "/api/alarms/journal.csv", READERS, backend=_ALARMS),
    RouteRule("GET", "/api/alarms/kpis", READERS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/ack", OPERATORS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/silence", OPERATORS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/reset", OPERATORS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/shelve", SUPERVISORS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/unshelve", SUPERVISORS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/out-of-service", ADMINS, backend=_ALARMS),
    RouteRule("POST", "/api/alarms/{key}/return-to-service", ADMINS, backend=_ALARMS),
    # A viewer account is how an auditor reads the ledger. Verify changes nothing: it is a POST
    # because it is slow, and one runs at a time per console.
    RouteRule("GET", "/api/audit", READERS, backend=_AUDIT),
    RouteRule("POST", "/api/audit/verify", READERS, backend=_AUDIT),
    RouteRule("GET", "/api/audit/export.csv", READERS, backend=_AUDIT),
    RouteRule("GET", "/api/audit/export.json", READERS, backend=_AUDIT),
)

# Fault drills, --sim only: these routes exist only in a simulated console holding the
# launcher's drill bench (web/_drills.py); outside --sim they are 404 whatever the role. Kept
# apart from ROUTE_RULES, which every console has.
SIM_ROUTE_RULES: tuple[RouteRule, ...] = (
    RouteRule("GET", "/drills", SUPERVISORS, page=True),
    RouteRule("GET", "/api/drills", SUPERVISORS, backend=_DRILLS),
    RouteRule("GET", "/api/drills/current", SUPERVISORS, backend=_DRILLS),
    RouteRule("POST", "/api/drills/runs", SUPERVISORS, backend=_DRILLS),
    RouteRule("POST", "/api/drills/runs/{run_id}/cancel", SUPERVISORS, backend=_DRILLS),
    RouteRule("GET", "/api/drills/runs/{run_id}/events", SUPERVISORS, backend=_DRILLS),
    RouteRule("GET", "/api/drills/runs/{run_id}/report", SUPERVISORS, backend=_DRILLS),
    RouteRule("GET", "/api/drills/runs/{run_id}/report.json", SUPERVISORS, backend=_DRILLS),
    RouteRule("GET", "/api/drills/runs/{run_id}/junit.xml", SUPERVISORS, backend=_DRILLS),
)

_BY_ROUTE = {(rule.method, rule.path): rule for rule in (*ROUTE_RULES, *SIM_ROUTE_RULES)}
if len(_BY_ROUTE) != len(ROUTE_RULES) + len(SIM_ROUTE_RULES):
    raise RuntimeError("ROUTE_RULES has two rows for the same method and path")


def rule_for(method: str, path: str) -> RouteRule | None:
    """The row for a route (its path template, e.g. `/api/jobs/{job_id}`), or None."""
    return _BY_ROUTE.get((method, path))
