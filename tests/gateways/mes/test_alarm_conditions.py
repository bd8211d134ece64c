"""Alarm conditions on the MES OPC UA server, on a real sim cell with real asyncua clients.

A guard door opened at the mock PLC becomes an OffNormalAlarmType event on the Server object;
an `mes` or viewer user may not acknowledge it (nothing reaches the alarm service), an admin
may (the alarm service records the admin as the person); stale EventIds and double
acknowledgements get Part 9's status codes; a late subscriber gets the condition through
ConditionRefresh.
"""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from asyncua import Client, ua
from asyncua.ua.uaerrors import UaStatusCodeError

from cell import AlarmInfo, AlarmPriority, AlarmState
from gateways.mes._conditions import SEVERITY, changed_views
from tests.conftest import RunningCell
from tests.gateways.mes.mes_support import Mes, connect, eventually

pytestmark = pytest.mark.timeout(90)

DOOR = "safety.guard_door_open"
ACKNOWLEDGE = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)
CONDITION_TYPE = ua.NodeId(ua.ObjectIds.ConditionType)
CONDITION_REFRESH = ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh)
HIGH = 700


class _Events:
    def __init__(self) -> None:
        self.received: list[Any] = []

    def event_notification(self, event: Any) -> None:
        self.received.append(event)

    def door(self) -> list[Any]:
        return [e for e in self.received if e.SourceName == DOOR]


async def _subscribe(client: Client) -> tuple[_Events, Any]:
    events = _Events()
    subscription = await client.create_subscription(50, events)
    await subscription.subscribe_events(client.nodes.server, ua.ObjectIds.OffNormalAlarmType)
    return events, subscription


async def _acknowledge(mes: Mes, condition: ua.NodeId, event_id: Any, comment: str) -> Any:
    request = ua.CallMethodRequest(
        ObjectId=condition,
        MethodId=ACKNOWLEDGE,
        InputArguments=[
            ua.Variant(event_id, ua.VariantType.ByteString),
            ua.Variant(ua.LocalizedText(comment), ua.VariantType.LocalizedText),
        ],
    )
    return (await mes.client.uaclient.call([request]))[0]


def _door_alarm(op1: httpx.Client) -> dict[str, Any]:
    return next(a for a in op1.get("/api/alarms").json() if a["key"] == DOOR)


def _state(event: Any, name: str) -> bool:
    return bool(getattr(event, f"{name}/Id"))


async def test_a_door_alarm_is_a_condition_only_an_admin_acknowledges(
    running_cell: RunningCell,
) -> None:
    op1 = running_cell.client("op1", "op1-sim")
    async with (
        connect(running_cell) as mes,
        connect(running_cell, user="admin", password="admin-sim") as admin,
    ):
        mes_events, _ = await _subscribe(mes.client)
        admin_events, _ = await _subscribe(admin.client)
        running_cell.mockplc("inject", "guard-open")
        try:
            raised = await eventually(
                lambda: _latest(mes_events.door()), 10, what="the door alarm event"
            )
            assert _state(raised, "ActiveState") is True
            assert _state(raised, "AckedState") is False
            assert raised.Severity == HIGH
            assert raised.Retain is True
            assert raised.SourceNode == mes.cell.nodeid
            assert raised.Message.Text
            condition = raised.NodeId
            assert condition.NamespaceIndex == mes.cell.nodeid.NamespaceIndex

            # An mes user is refused before anything is relayed; the alarm stays unacked.
            with pytest.raises(UaStatusCodeError) as refused:
                await _acknowledge(mes, condition, raised.EventId, "not mine to ack")
            assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
            assert _door_alarm(op1)["state"] == "unack_active"

            # An admin: a wrong EventId, then the right one with a comment.
            seen = await eventually(
                lambda: _latest(admin_events.door()), 5, what="the admin's door event"
            )
            wrong = await _acknowledge(admin, condition, b"no-such-event", "wrong one")
            assert wrong.StatusCode.value == ua.StatusCodes.BadEventIdUnknown
            done = await _acknowledge(admin, condition, seen.EventId, "door checked")
            assert done.StatusCode.is_good(), done.StatusCode
            acked = await eventually(
                lambda: _latest([e for e in admin_events.door() if _state(e, "AckedState")]),
                5,
                what="the acknowledged event",
            )
            assert _state(acked, "ActiveState") is True
            assert acked.Comment.Text == "door checked"
            assert acked.ClientUserId == "admin"
            assert acked.EventId != seen.EventId
            assert _door_alarm(op1)["state"] == "ack_active"
            journal = op1.get("/api/alarms/journal", params={"key": DOOR}).json()
            ack = next(e for e in journal if e["event"] == "ack")
            assert ack["person"] == "admin"
            assert ack["comment"] == "door checked"

            again = await _acknowledge(admin, condition, acked.EventId, "twice")
            assert again.StatusCode.value == ua.StatusCodes.BadConditionBranchAlreadyAcked

            # A late subscriber (an anonymous viewer in --sim) gets it by ConditionRefresh,
            # and may not acknowledge it either.
            async with connect(running_cell, user=None) as late:
                late_events, subscription = await _subscribe(late.client)
                assert late_events.door() == []
                refresh = ua.CallMethodRequest(
                    ObjectId=CONDITION_TYPE,
                    MethodId=CONDITION_REFRESH,
                    InputArguments=[
                        ua.Variant(subscription.subscription_id, ua.VariantType.UInt32)
                    ],
                )
                refreshed = (await late.client.uaclient.call([refresh]))[0]
                assert refreshed.StatusCode.is_good(), refreshed.StatusCode
                again_seen = await eventually(
                    lambda: _latest(late_events.door()), 5, what="the refreshed condition"
                )
                assert again_seen.NodeId == condition
                assert again_seen.Retain is True
                assert _state(again_seen, "AckedState") is True
                with pytest.raises(UaStatusCodeError) as viewer:
                    await _acknowledge(late, condition, again_seen.EventId, "viewer")
                assert viewer.value.code == ua.StatusCodes.BadUserAccessDenied
        finally:
            running_cell.mockplc("clear", "guard-open")


async def _latest(items: list[Any]) -> Any:
    return items[-1] if items else None


# -- the mapping, without a server ----------------------------------------------------------


def _alarm(state: AlarmState, **overlays: bool) -> AlarmInfo:
    return AlarmInfo(
        key=DOOR,
        text="Guard door open",
        priority=AlarmPriority.HIGH,
        state=state,
        latched=overlays.get("latched", False),
        shelved=overlays.get("shelved", False),
        suppressed=False,
        out_of_service=False,
        first_out=False,
        chattering=False,
        silenced=False,
        since_ns=1,
        action="close the door",
    )


def test_each_isa_18_2_state_maps_to_part_9_states_and_one_event_per_change() -> None:
    raised = changed_views({}, [_alarm(AlarmState.UNACK_ACTIVE)])
    door = raised[DOOR]
    assert (door.active, door.acked, door.retain, door.severity) == (True, False, True, HIGH)
    assert changed_views(raised, [_alarm(AlarmState.UNACK_ACTIVE)]) == {}  # no change, no event
    acked = changed_views(raised, [_alarm(AlarmState.ACK_ACTIVE)])[DOOR]
    assert (acked.active, acked.acked, acked.retain) == (True, True, True)
    returned = changed_views(raised, [_alarm(AlarmState.RETURNED_UNACK)])[DOOR]
    assert (returned.active, returned.acked, returned.retain) == (False, False, True)
    gone = changed_views({DOOR: acked}, [])[DOOR]  # cleared (or reset) and off the list
    assert (gone.active, gone.acked, gone.retain, gone.message) == (
        False,
        True,
        False,
        door.message,
    )
    assert changed_views({DOOR: gone}, []) == {}
    shelved = changed_views({DOOR: acked}, [_alarm(AlarmState.NORMAL, shelved=True)])[DOOR]
    assert (shelved.retain, shelved.shelved) == (False, True)
    assert [SEVERITY[p] for p in AlarmPriority] == [300, 500, 700, 900]
