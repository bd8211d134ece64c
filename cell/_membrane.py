"""Revocable wrappers: the issuer of a capability can cut it; calls through a cut one fail."""

from __future__ import annotations

from typing import Any

from cell._errors import REVOKED_MARKER


class Revoker:
    """The issuer's side of a revocable wrapper."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.reason = ""

    @property
    def revoked(self) -> bool:
        """Whether the wrapper has been cut."""
        return bool(self.reason)

    def revoke(self, reason: str) -> None:
        """Cut the wrapper; every later call fails with `capability revoked`."""
        if not self.reason:
            self.reason = reason or "revoked"


def revocable(interface: Any, target: Any, label: str) -> tuple[Any, Revoker]:
    """Wrap `target` (a capability client of `interface`) in a forwarder that can be revoked.

    Each method forwards with a tail call, so results, including capabilities, pass through
    untouched and the forwarder adds one hop, not a copy.
    """
    revoker = Revoker(label)
    methods: dict[str, Any] = {}
    for name in interface.schema.method_names:

        async def forward(self: Any, context: Any, _name: str = name) -> None:
            if revoker.revoked:
                raise PermissionError(f"{REVOKED_MARKER}: {revoker.label} ({revoker.reason})")
            request = target._request(_name)
            params = context.params
            for field in params.schema.fieldnames:
                if params._has(field) if _is_pointer(params, field) else True:
                    setattr(request, field, getattr(params, field))
            await context.tail_call(request)

        methods[name + "_context"] = forward
    type_name = "Revocable" + str(interface.schema.node.displayName).rsplit(":", 1)[-1]
    forwarder_type = type(type_name, (interface.Server,), methods)
    return forwarder_type(), revoker


def _is_pointer(params: Any, field: str) -> bool:
    # Unset pointer fields (text, struct, capability) must not be copied: reading an unset
    # capability gives a broken cap that would fail the forwarded call.
    proto = params.schema.fields[field].proto
    if str(proto.which()) != "slot":
        return False
    return str(proto.slot.type.which()) in {
        "text",
        "data",
        "list",
        "struct",
        "interface",
        "anyPointer",
    }
