"""Typed facades over the approval and identity capabilities: both sides, frozen values only.

Servers adapt plain Python handlers (the approval service's logic, or a test's fake) to the
capabilities of `approval.capnp` and `identity.capnp`; clients wrap a capability and return the
value types of `cell._approvaltypes`. Expected outcomes (refused, wrong password, four-eyes,
expired) travel as values; an exception here means the service failed, and reaches a client
as a `CapabilityError`.

One module per capability (`_lease`, `_requests` with its tickets, `_desk`, `_identity`,
`_useradmin`), and the wire conversions per schema (`_approvalwire`, `_identitywire`).
"""

from cell._approvalcaps._approvalwire import (
    decision_from_wire,
    decision_to_wire,
    lease_info_from_wire,
    lease_info_to_wire,
    lease_state_from_wire,
    lease_state_to_wire,
    record_from_wire,
    record_to_wire,
    request_from_wire,
    request_to_wire,
    signature_from_wire,
    signature_to_wire,
)
from cell._approvalcaps._certsessions import (
    CertificateSessionsClient,
    CertificateSessionsHandler,
    CertificateSessionsServer,
)
from cell._approvalcaps._desk import (
    ApprovalDeskClient,
    ApprovalDeskHandler,
    ApprovalDeskServer,
    approval_desk_minter,
)
from cell._approvalcaps._identity import IdentityClient, IdentityHandler, IdentityServer
from cell._approvalcaps._identitywire import (
    admin_result_from_wire,
    admin_result_to_wire,
    login_result_from_wire,
    login_result_to_wire,
    roles_from_wire,
    roles_to_wire,
    session_from_wire,
    session_to_wire,
    user_from_wire,
    user_to_wire,
)
from cell._approvalcaps._lease import (
    CycleLeaseClient,
    CycleLeaseServer,
    LeaseGrant,
    LeaseHandler,
    LeaseOffer,
)
from cell._approvalcaps._requests import (
    ApprovalRequestsClient,
    ApprovalRequestsHandler,
    ApprovalRequestsServer,
    ApprovalTicketClient,
    ApprovalTicketServer,
    AskOutcome,
    AskResult,
    TicketHandler,
    approval_requests_minter,
)
from cell._approvalcaps._useradmin import UserAdminClient, UserAdminHandler, UserAdminServer

__all__ = [
    "ApprovalDeskClient",
    "ApprovalDeskHandler",
    "ApprovalDeskServer",
    "ApprovalRequestsClient",
    "ApprovalRequestsHandler",
    "ApprovalRequestsServer",
    "ApprovalTicketClient",
    "ApprovalTicketServer",
    "AskOutcome",
    "AskResult",
    "CertificateSessionsClient",
    "CertificateSessionsHandler",
    "CertificateSessionsServer",
    "CycleLeaseClient",
    "CycleLeaseServer",
    "IdentityClient",
    "IdentityHandler",
    "IdentityServer",
    "LeaseGrant",
    "LeaseHandler",
    "LeaseOffer",
    "TicketHandler",
    "UserAdminClient",
    "UserAdminHandler",
    "UserAdminServer",
    "admin_result_from_wire",
    "admin_result_to_wire",
    "approval_desk_minter",
    "approval_requests_minter",
    "decision_from_wire",
    "decision_to_wire",
    "lease_info_from_wire",
    "lease_info_to_wire",
    "lease_state_from_wire",
    "lease_state_to_wire",
    "login_result_from_wire",
    "login_result_to_wire",
    "record_from_wire",
    "record_to_wire",
    "request_from_wire",
    "request_to_wire",
    "roles_from_wire",
    "roles_to_wire",
    "session_from_wire",
    "session_to_wire",
    "signature_from_wire",
    "signature_to_wire",
    "user_from_wire",
    "user_to_wire",
]
