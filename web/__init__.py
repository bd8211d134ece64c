"""The operator web console: live cell state over HTTP, never a safety function."""

from web._app import create_app

__all__ = ["create_app"]
