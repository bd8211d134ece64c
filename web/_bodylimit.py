"""Request bodies beyond a size are refused with a JSON 413, before they are read into memory.

FastAPI's own limit answers in plain text from outside the app's error handlers; this one keeps
the console's `{"error": ...}` shape.
"""

from __future__ import annotations

from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyLimit:
    """Refuses an HTTP request whose body is larger than `max_bytes`."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must not be negative, got {max_bytes}")
        self._app = app
        self._max_bytes = max_bytes

    def _error(self) -> str:
        return f"the request body is larger than {self._max_bytes} bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Refuse at once when Content-Length says too much, else count what arrives."""
        if scope["type"] != "http":
            await self._app(scope, receive, send)
            return
        declared = Headers(scope=scope).get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self._max_bytes:
            await JSONResponse({"error": self._error()}, status_code=413)(scope, receive, send)
            return
        received = 0

        async def counted_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self._max_bytes:
                    # Raised inside the app's body read, so its error handlers answer (in JSON).
                    raise HTTPException(413, self._error())
            return message

        await self._app(scope, counted_receive, send)
