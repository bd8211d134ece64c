"""The one error a bad configuration raises."""

from __future__ import annotations


class ConfigError(Exception):
    """The configuration cannot be used; the message says which key and why."""
