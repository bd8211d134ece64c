"""The session cookie: how it is set and cleared, in one place so every answer agrees."""

from __future__ import annotations

from starlette.responses import Response

SESSION_COOKIE = "cell_session"


def set_session_cookie(response: Response, token: str, *, secure: bool) -> None:
    """Hand the browser the session token where no script can read it."""
    # No Max-Age: the cookie dies with the browser; the identity service ends the session
    # itself on inactivity or at its expiry, and the console asks it on every request.
    response.set_cookie(
        SESSION_COOKIE, token, path="/", httponly=True, samesite="strict", secure=secure
    )


def clear_session_cookie(response: Response, *, secure: bool) -> None:
    """Tell the browser to forget the session token."""
    response.delete_cookie(
        SESSION_COOKIE, path="/", httponly=True, samesite="strict", secure=secure
    )
