"""Security headers on every response, as pure ASGI middleware so streams pass through untouched."""

from __future__ import annotations

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)

_ALWAYS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=(), usb=(), serial=()",
}


def cache_policy(path: str) -> str:
    """Live state must never come from a cache; static files may, after revalidating."""
    if path.startswith("/static/"):
        # No build step means no hashed file names, so a cached script must be revalidated.
        return "no-cache"
    return "no-store"


class SecurityHeaders:
    """Adds the console's security and cache headers to every HTTP response."""

    def __init__(self, app: ASGIApp) -> None:
        self._app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on, adding the headers when the response starts."""
        if scope["type"] != "http":
            await self._app(scope, receive, send)
            return
        cache_control = cache_policy(scope["path"])

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in _ALWAYS.items():
                    # A response may bring a stricter or its own policy (the drill report's).
                    if name == "Content-Security-Policy" and name in headers:
                        continue
                    headers[name] = value
                headers["Cache-Control"] = cache_control
            await send(message)

        await self._app(scope, receive, send_with_headers)
