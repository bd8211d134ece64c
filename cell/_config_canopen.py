"""The `[canopen]` settings: the CAN interface and the drives on it, checked."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cell._configerror import ConfigError

if TYPE_CHECKING:
    from cell._config import Settings

CANOPEN_INTERFACES = frozenset({"socketcand", "socketcan"})
CANOPEN_NODE_ID_MAX = 127
_DRIVE_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789_")


def drive_nodes(settings: Settings) -> tuple[tuple[str, int], ...]:
    """The drives of `[canopen] nodes` as (name, node id) pairs, in the order given."""
    nodes: list[tuple[str, int]] = []
    for item in settings.canopen_nodes.split(","):
        if not item.strip():
            continue
        name, sep, number = item.partition("=")
        name, number = name.strip(), number.strip()
        if not sep or not number.isdigit():
            raise ConfigError(f"[canopen] nodes: {item.strip()!r}: expected name=node_id")
        if not name or len(name) > 32 or not set(name) <= _DRIVE_NAME_CHARS:
            raise ConfigError(f"[canopen] nodes: drive name {name!r}: 1 to 32 of a-z, 0-9 and _")
        node_id = int(number)
        if not 1 <= node_id <= CANOPEN_NODE_ID_MAX:
            raise ConfigError(f"[canopen] nodes: {name}: node id {node_id} outside 1..127")
        if any(n == name or i == node_id for n, i in nodes):
            raise ConfigError(f"[canopen] nodes: {name}={node_id}: a name or node id twice")
        nodes.append((name, node_id))
    return tuple(nodes)


def check_canopen(settings: Settings) -> None:
    """Refuse a `[canopen]` section the CANopen gateway could not use."""
    if settings.canopen_interface not in CANOPEN_INTERFACES:
        raise ConfigError(
            f"[canopen] interface {settings.canopen_interface!r}: expected socketcand or "
            "socketcan (never udp_multicast: its frames leave the machine)"
        )
    if not settings.canopen_channel or not settings.canopen_channel.isprintable():
        raise ConfigError("[canopen] channel: a CAN interface or bus name must be given")
    if not settings.canopen_host:
        raise ConfigError("[canopen] host: a peer address must be given explicitly")
    drive_nodes(settings)
    if not 50 <= settings.canopen_heartbeat_timeout_ms <= 10_000:
        raise ConfigError(
            f"[canopen] heartbeat_timeout_ms: {settings.canopen_heartbeat_timeout_ms} "
            "outside 50..10000"
        )
    if not 100 <= settings.canopen_data_age_limit_ms <= 5000:
        raise ConfigError(
            f"[canopen] data_age_limit_ms: {settings.canopen_data_age_limit_ms} outside 100..5000"
        )
    if not 0.01 <= settings.canopen_sdo_timeout_s <= 5:
        raise ConfigError(
            f"[canopen] sdo_timeout_s: {settings.canopen_sdo_timeout_s} outside 0.01..5"
        )
