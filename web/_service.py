"""The web service process: mirrors the granted read-only state and serves the console."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator, Generator

import uvicorn

from cell import (
    CellStatus,
    Exports,
    Feed,
    SafetySnapshot,
    ServiceContext,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from web._app import create_app
from web._server import ConsoleServer

log = logging.getLogger(__name__)


class _EmbeddedServer(ConsoleServer):
    """The console server without its own signal handling: the runtime owns SIGTERM/SIGINT."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        """Leave signals to the service runtime."""
        yield


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Start the HTTP console on the configured address; stop it on the way out."""
    settings = context.settings
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(mirror_safety(context.grants, safety, context.clock))
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    app = create_app(safety=safety, cell=status, sim=settings.sim)
    config = uvicorn.Config(
        app,
        host=settings.web_host,
        port=settings.web_port,
        log_config=None,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=1,
    )
    server = _EmbeddedServer(config)
    serving = context.tasks.create_task(server.serve())
    while not server.started:
        if serving.done():
            raise RuntimeError(
                f"the console could not listen on {settings.web_host}:{settings.web_port}"
            )
        await context.clock.sleep(0.02)
    log.info("console listening", extra={"url": f"http://{settings.web_host}:{settings.web_port}/"})
    try:
        yield Exports()
    finally:
        server.should_exit = True
        with contextlib.suppress(Exception):
            await serving
