"""The CertificateSessions capability: identity sessions for X.509 users the OPC UA gateway
verified. The identity service bounds what the gateway may vouch for (cell.approval._certsessions).
"""

from __future__ import annotations

from typing import Any, Protocol

from cell import _schema as schema
from cell._approvalcaps._identitywire import login_result_from_wire, login_result_to_wire
from cell._approvaltypes import LoginResult, Role
from cell._errors import rpc_call

_ROLE_BY_NAME = {role.value: role for role in Role}


class CertificateSessionsHandler(Protocol):
    """What a CertificateSessions server delegates to (the identity service)."""

    async def open_certificate_session(
        self, name: str, role: Role, thumbprint: str, terminal: str
    ) -> LoginResult:
        """A session for a verified certificate user, or why not."""
        ...


class CertificateSessionsServer(schema.identity.CertificateSessions.Server):  # type: ignore[misc]
    """Serves a CertificateSessionsHandler as the CertificateSessions capability."""

    def __init__(self, handler: CertificateSessionsHandler) -> None:
        self._handler = handler

    async def open(
        self, name: str, role: Any, thumbprint: str, terminal: str, _context: Any, **_: Any
    ) -> None:
        """Open a session for a certificate user."""
        result = await self._handler.open_certificate_session(
            str(name), _ROLE_BY_NAME[str(role)], str(thumbprint), str(terminal)
        )
        login_result_to_wire(result, _context.results.init("result"))


class CertificateSessionsClient:
    """Opening identity sessions for certificate users, as the OPC UA gateway does."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def open(self, name: str, role: Role, thumbprint: str, terminal: str) -> LoginResult:
        """A session for the certificate user `name`; refused with the reason otherwise."""
        response = await self._cap.open(name, role.value, thumbprint, terminal)
        return login_result_from_wire(response.result)
