"""Who is calling, and may they: the one check every route goes through before it runs.

The session token lives in an HttpOnly cookie and means something only to the identity service,
which is asked about it on every request. The CSRF token is an HMAC of the session token under
the install's secret, so it needs no storage, dies with the session and cannot be made without
the secret; every mutating call must send it in `X-CSRF-Token`.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyCookie, APIKeyHeader

from cell._approvaltypes import Role, Session
from cell._types import Actor, AuditEntryDraft
from web._console import Console, ConsoleDep
from web._cookies import SESSION_COOKIE
from web._errors import ApiError, LoginRequired, PageRefused, calling
from web._roles import RouteRule, rule_for
from web._seatledger import end_seat_of

CSRF_HEADER = "X-CSRF-Token"

# Requests a page makes by itself, not a person: they do not keep a control seat held.
_NOT_ACTIVITY = frozenset({"/api/events", "/api/seat"})
SERVICE_NAME = "web"

_session_cookie = APIKeyCookie(
    name=SESSION_COOKIE,
    auto_error=False,
    scheme_name="session",
    description="Set by `POST /api/session`; HttpOnly, SameSite=Strict.",
)
_csrf_header = APIKeyHeader(
    name=CSRF_HEADER,
    auto_error=False,
    scheme_name="csrf",
    description="The `csrf_token` of the session; required on every call that changes something.",
)


def csrf_token(secret: bytes, session_token: str) -> str:
    """The CSRF token that goes with a session token."""
    return hmac.new(secret, session_token.encode(), hashlib.sha256).hexdigest()


def csrf_matches(secret: bytes, session_token: str, presented: str | None) -> bool:
    """True when `presented` is the session's CSRF token (compared in constant time)."""
    if not presented:
        return False
    return hmac.compare_digest(csrf_token(secret, session_token).encode(), presented.encode())


def client_address(request: Request) -> str:
    """The peer's address as the server saw it (forwarded headers are not believed here)."""
    return request.client.host if request.client is not None else "unknown"


def login_source(address: str) -> str:
    """Where a login came from, for the identity service that counts failed logins per source."""
    return f"http:{address}"


def session_tag(session_token: str) -> str:
    """A short name for a session that says nothing about its token (for ledgers and logs)."""
    return hashlib.sha256(session_token.encode()).hexdigest()[:12]


@dataclass(frozen=True, slots=True)
class Caller:
    """The verified person behind a request, and where they sit."""

    session: Session
    # Client address and session tag: which console, and which login on it.
    terminal: str

    @property
    def actor(self) -> Actor:
        """Who the request is made for, as other services record it."""
        # The session goes with it: the service that acts resolves the person from it itself.
        return Actor(
            service=SERVICE_NAME,
            person=self.session.username,
            terminal=self.terminal,
            session=self.session.token,
        )


async def authorise(
    request: Request,
    console: ConsoleDep,
    token: Annotated[str | None, Security(_session_cookie)],
    presented_csrf: Annotated[str | None, Security(_csrf_header)],
) -> Caller | None:
    """Refuse the request unless the route's rule lets this session make it; None if public."""
    rule = _rule_of(request)
    if rule is None:
        raise ApiError(403, "denied: this route has no authorisation rule")
    if rule.public:
        return None
    if not token:
        raise LoginRequired("log in first", page=rule.page, stale_cookie=False)
    # Before the identity service is asked: a forged request costs no call and refreshes nothing.
    if rule.mutating and not csrf_matches(console.secret, token, presented_csrf):
        raise ApiError(
            403,
            f"missing or wrong {CSRF_HEADER} header: send the csrf_token of your session",
        )
    calling(request, "identity")
    session = await console.identity.check(token)
    calling(request, rule.backend)
    if session is None:
        await end_seat_of(console, token)
        raise LoginRequired(
            "your session has ended; log in again", page=rule.page, stale_cookie=True
        )
    if not rule.allows(session.roles):
        reason = (
            f"your roles ({_names(session.roles) or 'none'}) may not do this; "
            f"it needs {_names(rule.roles, ' or ')}"
        )
        if rule.mutating:
            await _record_denial(console, request, session, reason)
        if rule.page:
            raise PageRefused(reason)
        raise ApiError(403, reason)
    if rule.path not in _NOT_ACTIVITY:
        # The person did something: a control seat they hold stays theirs.
        console.seat.touch(token)
    return Caller(session, f"{client_address(request)}#{session_tag(token)}")


async def _record_denial(console: Console, request: Request, session: Session, reason: str) -> None:
    # A verified person tried to change something their role does not allow: auditors want it.
    if console.record is None:
        return
    path = getattr(request.scope.get("route"), "path_format", request.url.path)
    draft = AuditEntryDraft(
        action="web.denied",
        result="refused",
        person=session.username,
        parameters={"method": request.method, "route": str(path), "reason": reason},
    )
    try:
        await console.record(draft)
    except Exception:
        logging.getLogger(__name__).warning("could not record a refused request in the ledger")


def _rule_of(request: Request) -> RouteRule | None:
    path = getattr(request.scope.get("route"), "path_format", None)
    return rule_for(request.method, path) if isinstance(path, str) else None


def _names(roles: frozenset[Role], joiner: str = ", ") -> str:
    return joiner.join(sorted(role.value for role in roles))


async def _caller(caller: Annotated[Caller | None, Depends(authorise)]) -> Caller:
    if caller is None:
        raise RuntimeError("a public route asked for the caller; its rule should not be public")
    return caller


CallerDep = Annotated[Caller, Depends(_caller)]
"""The verified caller of a route that needs a session (every route but the login)."""

AuthoriseDep = Depends(authorise)
"""The check itself, applied to the whole app so a new route is denied until it has a rule."""
