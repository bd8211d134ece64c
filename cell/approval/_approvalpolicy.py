"""Who may ask for, sign and revoke what, and what a request must be to be taken at all.

Each action has a policy: whether this version can execute it, and its four-eyes rule. A request
is checked against its action's policy, the cell's programs, the limits on its texts and the
roles its requester holds now; the answer is "" or a sentence saying why not.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from cell._approvaltypes import ApprovalAction, ApprovalRequest, Role

ASK_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN, Role.MES})
SIGN_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
REVOKE_ROLES = frozenset({Role.SUPERVISOR, Role.ADMIN})
VIAS = frozenset({"web", "mes", "cli"})
MAX_RUNS = 100_000
MAX_TEXT = 128
MAX_COMMENT = 2000


@dataclass(frozen=True, slots=True)
class ActionPolicy:
    """How one action is approved: whether it can be executed, and the four-eyes rule."""

    action: ApprovalAction
    executable: bool
    four_eyes: bool = True
    # Roles whose holders may approve their own request of this action despite four-eyes.
    self_approval_roles: frozenset[Role] = frozenset()


POLICIES: Mapping[ApprovalAction, ActionPolicy] = {
    ApprovalAction.RUN_PROGRAM: ActionPolicy(ApprovalAction.RUN_PROGRAM, executable=True),
    # After a trip the PLC has aborted the program: resuming is selecting and starting again.
    ApprovalAction.RESUME_AFTER_TRIP: ActionPolicy(
        ApprovalAction.RESUME_AFTER_TRIP, executable=True
    ),
    # A robot fault reset (never a safety reset): executed by this service once signed.
    ApprovalAction.FAULT_RESET: ActionPolicy(ApprovalAction.FAULT_RESET, executable=True),
    # Drive commands through gateways.canopen, executed by this service once signed. Enabling a
    # drive and resetting its fault get four eyes, as the robot fault reset; switching a drive
    # off must not wait on a second person, yet it is still a signed, recorded request.
    ApprovalAction.DRIVE_ENABLE: ActionPolicy(ApprovalAction.DRIVE_ENABLE, executable=True),
    ApprovalAction.DRIVE_DISABLE: ActionPolicy(
        ApprovalAction.DRIVE_DISABLE, executable=True, four_eyes=False
    ),
    ApprovalAction.DRIVE_FAULT_RESET: ActionPolicy(
        ApprovalAction.DRIVE_FAULT_RESET, executable=True
    ),
}
# Actions executed by this service at signing (no lease): their request names no program.
SIGNED_COMMANDS = frozenset(
    {
        ApprovalAction.FAULT_RESET,
        ApprovalAction.DRIVE_ENABLE,
        ApprovalAction.DRIVE_DISABLE,
        ApprovalAction.DRIVE_FAULT_RESET,
    }
)


def check_request(
    request: ApprovalRequest,
    *,
    policies: Mapping[ApprovalAction, ActionPolicy],
    programs: frozenset[int],
    roles_of: Callable[[str], frozenset[Role] | None],
    drives: frozenset[str] = frozenset(),
) -> str:
    """Why a request cannot be accepted, or "" (`roles_of` gives an enabled user's roles now;
    `drives` are the cell's drives by name)."""
    policy = policies.get(request.action)
    if policy is None or not policy.executable:
        return f"{request.action.value} cannot be approved and executed by this version"
    if request.action.drive_action:
        if set(request.parameters) != {"drive"}:
            return f"{request.action.value} names its drive and nothing else (parameter drive)"
        if request.drive not in drives:
            known = ", ".join(sorted(drives)) or "none configured"
            shown = request.drive[:MAX_TEXT]
            return f"{shown!r} is not one of the cell's drives ({known})"
    elif request.parameters:
        return f"{request.action.value} takes no parameters"
    if request.action in SIGNED_COMMANDS:
        if request.program or request.runs != 1:
            words = (
                "a fault reset"
                if request.action is ApprovalAction.FAULT_RESET
                else "a drive command"
            )
            return f"{words} names no program and runs once (program 0, runs 1)"
    elif request.program not in programs:
        known = ", ".join(str(p) for p in sorted(programs))
        return f"program {request.program} is not one of this cell's programs ({known})"
    elif not 1 <= request.runs <= MAX_RUNS:
        return f"runs must be 1..{MAX_RUNS}, got {request.runs}"
    if request.via not in VIAS:
        return f"via must be one of {', '.join(sorted(VIAS))}, got {request.via!r}"
    requester = request.requester
    texts = (request.job_order_id, requester.service, requester.person, requester.terminal)
    if any(len(text) > MAX_TEXT for text in texts):
        return f"job order id, service, person and terminal: at most {MAX_TEXT} characters"
    if not requester.person:
        return "the request names no person (requester.person)"
    roles = roles_of(requester.person)
    if roles is None:
        return f"{requester.person!r} is not a known, enabled user"
    if not roles & ASK_ROLES:
        shown = ", ".join(sorted(role.value for role in roles))
        return f"{requester.person} ({shown}) may not ask for approval"
    return ""
