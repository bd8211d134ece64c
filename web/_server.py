"""A uvicorn server that ends the console's event streams before it drains connections."""

from __future__ import annotations

import socket

import uvicorn
from fastapi import FastAPI

from web._console import console_of


class ConsoleServer(uvicorn.Server):
    """Use this instead of `uvicorn.Server` for an app from `create_app`.

    uvicorn waits for open responses to finish before it sends the lifespan shutdown, and an
    event stream never finishes by itself, so a plain server hangs on shutdown while a browser
    is connected. This one closes the streams first.
    """

    def __init__(self, config: uvicorn.Config) -> None:
        if not isinstance(config.app, FastAPI):
            raise TypeError("ConsoleServer serves an app built by web.create_app")
        self._console = console_of(config.app)
        super().__init__(config)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        """End the event streams, then shut down as uvicorn does."""
        self._console.hub.close()
        await super().shutdown(sockets)
