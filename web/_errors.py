"""Every answer other than success, as JSON `{"error": ...}`, decided here and nowhere else.

Routes raise `ApiError` (or let a `cell.CapabilityError` through); this module turns those,
FastAPI's validation errors and anything unexpected into JSON. A person never sees a traceback.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import TypeAlias

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from cell._clock import Clock
from cell._errors import CapabilityError
from web._cookies import clear_session_cookie
from web._roles import rule_for

log = logging.getLogger(__name__)

ErrorValue: TypeAlias = str | int | None
# FastAPI's `responses=`: documented answers by status code.
Responses: TypeAlias = dict[int | str, dict[str, object]]

LOGIN_PAGE = "/login"


class ErrorOut(BaseModel):
    """Every refusal and failure: what went wrong, in words for a person."""

    model_config = ConfigDict(frozen=True)

    error: str


class FieldErrorOut(ErrorOut):
    """A request the console could not accept: which field, and why (422)."""

    field: str | None = Field(description="The field at fault (dotted for nested), if one is.")


class RefusalOut(FieldErrorOut):
    """A job transition the jobs service refused, with its ISA-95 ReturnStatus."""

    refusal: str = Field(description="unknown_job_order_id, invalid_state, ...")
    return_status: int = Field(description="ISA-95 ReturnStatus bits.")


def answer(description: str, model: type[BaseModel] = ErrorOut) -> dict[str, object]:
    """One documented answer of a route, for FastAPI's `responses=`."""
    return {"model": model, "description": description}


# The answers every guarded route can give, for OpenAPI.
COMMON_RESPONSES: Responses = {
    401: answer("No session, or it has ended: log in."),
    403: answer("Your role may not do this, or the X-CSRF-Token header is missing or wrong."),
    422: answer("The request names the field it got wrong.", FieldErrorOut),
    503: answer("A service behind the console is down or restarting; try again."),
}


class ApiError(Exception):
    """A refusal with its HTTP status: the body is `{"error": error, **extra}`."""

    def __init__(
        self,
        status_code: int,
        error: str,
        extra: Mapping[str, ErrorValue] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(error)
        self.status_code = status_code
        self.error = error
        self.extra = dict(extra or {})
        self.headers = dict(headers or {})


class LoginRequired(Exception):
    """No valid session: a 401 for the API, a redirect to the login page for a page."""

    def __init__(self, reason: str, *, page: bool, stale_cookie: bool) -> None:
        super().__init__(reason)
        self.reason = reason
        self.page = page
        self.stale_cookie = stale_cookie


class PageRefused(Exception):
    """A page the session's roles may not see: answered 403 with an HTML page that says why and
    leads back, not with the API's JSON."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# While a service is down every poll of every open page answers 503: log at most one line per
# service in this time (the grant keeper logs the revocation and the recovery themselves).
OUTAGE_LOG_EVERY_S = 30.0


def install_error_handlers(app: FastAPI, *, secure_cookies: bool, clock: Clock) -> None:
    """Make every failure of `app` answer as JSON, in the console's one error shape."""
    last_logged_s: dict[str, float] = {}
    suppressed: dict[str, int] = {}

    async def api_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, ApiError)
        return JSONResponse(
            {"error": exc.error, **exc.extra}, status_code=exc.status_code, headers=exc.headers
        )

    async def login_required(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, LoginRequired)
        response: Response
        if exc.page:
            response = RedirectResponse(LOGIN_PAGE, status_code=303)
        else:
            response = JSONResponse({"error": exc.reason}, status_code=401)
        if exc.stale_cookie:
            clear_session_cookie(response, secure=secure_cookies)
        return response

    async def page_refused(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, PageRefused)
        console = request.app.state.console
        return console.templates.TemplateResponse(  # type: ignore[no-any-return]
            request, "refused.html", {"reason": exc.reason, "sim": console.sim}, status_code=403
        )

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if exc.status_code == 400:
            # The framework's answer to a body it cannot even decode (not UTF-8, say): refused
            # like any other body that is not JSON, with the 422 the schema documents.
            return JSONResponse({"error": "the body is not valid JSON", "field": None}, 422)
        return JSONResponse(
            {"error": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers
        )

    async def invalid_request(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        field, error = describe_validation_error(exc.errors())
        return JSONResponse({"error": error, "field": field}, status_code=422)

    async def service_down(request: Request, exc: Exception) -> Response:
        service = _backend_of(request)
        now_s = clock.monotonic_ns() / 1e9
        if now_s - last_logged_s.get(service, -OUTAGE_LOG_EVERY_S) >= OUTAGE_LOG_EVERY_S:
            log.warning(
                "%s %s answered 503: %s service unavailable (%s); %d more since the last such line",
                request.method,
                request.url.path,
                service or "a",
                exc,
                suppressed.pop(service, 0),
            )
            last_logged_s[service] = now_s
        else:
            suppressed[service] = suppressed.get(service, 0) + 1
        what = f"the {service} service" if service else "a service the console needs"
        return JSONResponse({"error": f"{what} is unavailable, try again"}, status_code=503)

    async def unexpected(request: Request, exc: Exception) -> Response:
        log.exception("%s %s failed", request.method, request.url.path, exc_info=exc)
        return JSONResponse(
            {"error": "the console failed to answer; the failure is in its log"}, status_code=500
        )

    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(LoginRequired, login_required)
    app.add_exception_handler(PageRefused, page_refused)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(RequestValidationError, invalid_request)
    app.add_exception_handler(CapabilityError, service_down)
    app.add_exception_handler(Exception, unexpected)


_LOCATIONS = frozenset({"body", "query", "path", "header", "cookie"})


def describe_validation_error(errors: Sequence[object]) -> tuple[str | None, str]:
    """The first error of a FastAPI validation failure as (field, message), never echoing input."""
    first = errors[0] if errors else {}
    if not isinstance(first, Mapping):
        return None, "the request is not valid"
    kind = str(first.get("type", ""))
    loc = [part for part in first.get("loc", ()) if isinstance(part, str | int)]
    if loc and loc[0] in _LOCATIONS:
        loc = loc[1:]
    if kind == "json_invalid":
        return None, "the body is not valid JSON"
    field = ".".join(str(part) for part in loc) or None
    if kind == "missing":
        return field, f"{field} is required" if field else "a JSON body is required"
    if kind == "extra_forbidden":
        return field, f"{field} is not a known field"
    message = str(first.get("msg", "is not valid"))
    if field is None:
        return None, f"the body is not valid: {message}"
    return field, f"{field}: {message}"


# Set by the session check while it asks the identity service, so a failure there names it.
CALLING = "cell_calling"


def calling(request: Request, service: str) -> None:
    """Note which service the request is about to call, for the 503 should it be down."""
    request.scope[CALLING] = service


def _backend_of(request: Request) -> str:
    noted = request.scope.get(CALLING)
    if isinstance(noted, str):
        return noted
    route = request.scope.get("route")
    path = getattr(route, "path_format", None)
    if not isinstance(path, str):
        return ""
    rule = rule_for(request.method, path)
    return rule.backend if rule is not None else ""


# What an Int64 of nanoseconds since 1970 can hold, the services' time fields.
_NS_LIMIT = 2**63


def checked_ns(field: str, ns: int) -> int:
    """A query time in ns, refused (422 naming the field) when no service field can hold it."""
    if not -_NS_LIMIT <= ns < _NS_LIMIT:
        raise ApiError(422, f"{field}: give a time between 1678 and 2261", extra={"field": field})
    return ns
