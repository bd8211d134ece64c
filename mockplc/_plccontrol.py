"""The control protocol's requests, checked and answered by a running mock PLC.

One JSON object in, one out (docs/mockplc.md, "Control protocol"); a bad request is an answer
with `ok: false`, never an exception.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from mockplc._faulttypes import FaultError

if TYPE_CHECKING:
    from mockplc._plc import MockPlc

CONTROL_OPS = ("inject", "clear", "status", "journal", "drives", "can-journal")


def _since(request: Mapping[str, object]) -> int | None:
    since = request.get("since", 0)
    if not isinstance(since, int) or isinstance(since, bool) or since < 0:
        return None
    return since


async def answer_control(plc: MockPlc, request: Mapping[str, object]) -> dict[str, object]:
    """Answer one control-protocol request."""
    op = request.get("op")
    try:
        match op:
            case "inject":
                kind, args = request.get("kind"), request.get("args", {})
                if not isinstance(kind, str):
                    return {"ok": False, "error": "inject needs a string 'kind'"}
                if not isinstance(args, dict):
                    return {"ok": False, "error": "'args' must be a JSON object"}
                return (await plc.inject_from_json(kind, args)).to_json()
            case "clear":
                if request.get("all") is True:
                    return (await plc.clear_all()).to_json()
                kind = request.get("kind")
                if not isinstance(kind, str):
                    return {"ok": False, "error": "clear needs a string 'kind' or all=true"}
                return (await plc.clear(kind)).to_json()
            case "status":
                return {"ok": True, **plc.status()}
            case "drives":
                return {"ok": True, "drives": [d.to_json() for d in plc.can.snapshots()]}
            case "journal" | "can-journal":
                since = _since(request)
                if since is None:
                    return {"ok": False, "error": "'since' must be a non-negative integer"}
                if op == "journal":
                    entries = [entry.to_json() for entry in plc.journal(since)]
                    return {"ok": True, "entries": entries, "next": plc.journal_total}
                can_entries = [entry.to_json() for entry in plc.can.journal_since(since)]
                return {"ok": True, "entries": can_entries, "next": plc.can.journal.total}
            case _:
                known = ", ".join(CONTROL_OPS)
                return {"ok": False, "error": f"unknown op {op!r} (known: {known})"}
    except FaultError as err:
        return {"ok": False, "error": str(err)}
