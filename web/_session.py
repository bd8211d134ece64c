"""`/api/session`: log in, see who you are, log out. The identity service checks the password."""

from __future__ import annotations

import contextlib
import logging
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Cookie, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from cell._approvaltypes import Role, Session
from cell._errors import CapabilityError
from web._auth import CallerDep, client_address, csrf_token, login_source, session_tag
from web._console import Console, ConsoleDep
from web._cookies import SESSION_COOKIE, clear_session_cookie, set_session_cookie
from web._errors import COMMON_RESPONSES, ApiError, answer
from web._models import wall_time
from web._roles import CONSOLE_ROLES
from web._seatledger import end_seat_of

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api", tags=["session"], responses=COMMON_RESPONSES)

GENERIC_LOGIN_REFUSAL = "wrong user name or password"


class LoginIn(BaseModel):
    """A person's credentials, relayed to the identity service and never kept."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    username: Annotated[str, Field(min_length=1, max_length=128)]
    password: Annotated[str, Field(min_length=1, max_length=1024)]


class SessionOut(BaseModel):
    """Who is logged in, and the CSRF token every mutating call must send."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    user: str
    roles: list[Role]
    csrf_token: str = Field(description="Send it as `X-CSRF-Token` on every mutating call.")
    expires_at: datetime | None = Field(description="When the session ends at the latest.")


def _session_out(console: Console, session: Session) -> SessionOut:
    return SessionOut(
        user=session.username,
        roles=sorted(session.roles, key=lambda role: role.value),
        csrf_token=csrf_token(console.secret, session.token),
        expires_at=wall_time(session.expires_at_ns),
    )


@router.post(
    "/session",
    response_model=SessionOut,
    responses={
        401: answer("The identity service did not accept the credentials."),
        403: answer("The account may not use the console (the MES machine account)."),
        429: answer("Too many failed logins from this address; see Retry-After."),
    },
)
async def log_in(
    body: LoginIn,
    request: Request,
    response: Response,
    console: ConsoleDep,
    old_token: Annotated[str | None, Cookie(alias=SESSION_COOKIE, include_in_schema=False)] = None,
) -> SessionOut:
    """Log in: sets the HttpOnly session cookie and returns the CSRF token."""
    address = client_address(request)
    # The identity service counts failed logins per source and refuses a locked one; it logs
    # and records them itself, so the console neither counts nor logs them a second time.
    result = await console.identity.login(
        body.username, body.password, address, login_source(address)
    )
    session = result.session
    if not result.ok or session is None:
        if result.retry_after_s:
            raise ApiError(
                429,
                result.reason or f"too many failed logins; try again in {result.retry_after_s} s",
                headers={"Retry-After": str(result.retry_after_s)},
            )
        raise ApiError(401, result.reason or GENERIC_LOGIN_REFUSAL)
    if not session.roles & CONSOLE_ROLES:
        # The password was right, so the session exists: end it rather than leave it unused.
        await _end_quietly(console, session.token)
        raise ApiError(
            403,
            "this account may not use the console: the MES machine account works over OPC UA",
        )
    if old_token and old_token != session.token:
        await _end_quietly(console, old_token)
    set_session_cookie(response, session.token, secure=console.secure_cookies)
    log.info(
        "console login",
        extra={"user": session.username, "address": address, "session": session_tag(session.token)},
    )
    return _session_out(console, session)


@router.get("/session", response_model=SessionOut)
async def read_session(caller: CallerDep, console: ConsoleDep) -> SessionOut:
    """The logged-in user, their roles and the session's CSRF token (for a reloaded page)."""
    return _session_out(console, caller.session)


@router.delete("/session", status_code=204, response_class=Response)
async def log_out(caller: CallerDep, console: ConsoleDep) -> Response:
    """Log out: ends the session at the identity service and clears the cookie; a control seat
    the session held is released."""
    await end_seat_of(console, caller.session.token)
    await console.identity.logout(caller.session.token)
    response = Response(status_code=204)
    clear_session_cookie(response, secure=console.secure_cookies)
    return response


async def _end_quietly(console: Console, token: str) -> None:
    # Best effort: the session times out by itself if the identity service cannot hear this.
    with contextlib.suppress(CapabilityError):
        await console.identity.logout(token)
