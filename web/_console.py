"""What the routes see: the console's feeds and settings, handed in by `create_app`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, FastAPI, Request
from fastapi.templating import Jinja2Templates

from cell._feed import Feed
from cell._types import CellStatus, SafetySnapshot
from web._hub import StatusHub


@dataclass(frozen=True, slots=True)
class Console:
    """The console's state for one app: read-only feeds, the status hub and how it runs."""

    safety: Feed[SafetySnapshot]
    cell: Feed[CellStatus]
    hub: StatusHub
    templates: Jinja2Templates
    sim: bool
    heartbeat_s: float


def console_of(app: FastAPI) -> Console:
    """The console an app built by `create_app` carries."""
    console = app.state.console
    if not isinstance(console, Console):
        raise TypeError("this app was not built by web.create_app")
    return console


def _request_console(request: Request) -> Console:
    return console_of(request.app)


ConsoleDep = Annotated[Console, Depends(_request_console)]
