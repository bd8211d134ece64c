"""The operator web console: live cell state and the operator API over HTTP, never a safety
function."""

from web._app import create_app
from web._ports import ApprovalDeskPort, IdentityPort, JobOrdersPort

__all__ = ["ApprovalDeskPort", "IdentityPort", "JobOrdersPort", "create_app"]
