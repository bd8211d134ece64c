"""Every fault the mock PLC can inject, seen end to end: mock → gateway → web → /api/status.

Each safety-relevant fault must make the console say NOT SAFE with a named reason; the faults
that are not about safety (a robot fault, a chattering part sensor) must show in the cell status
without being passed off as a safety problem.
"""

from __future__ import annotations

from typing import Any

import pytest

from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(120)

# kind and arguments → the reasons of which at least one must be named while it is active.
SAFETY_FAULTS: list[tuple[list[str], set[str]]] = [
    (["estop"], {"estop"}),
    (["estop", "2"], {"estop"}),
    (["guard-open"], {"guard_door_open"}),
    (["light-curtain"], {"light_curtain_interrupted"}),
    (["safety-plc-fault", "7"], {"safety_plc_fault"}),
    (["freeze-heartbeat"], {"plc_heartbeat_stale"}),
    (["freeze-safety-heartbeat"], {"safety_plc_heartbeat_stale"}),
    (["drop-link"], {"link_down"}),
    (["blackhole"], {"data_stale", "link_down"}),
    (["latency", "600"], {"data_stale", "link_down"}),
    (["truncate"], {"data_stale", "link_down"}),
    # The PLC answers, refusing: not a lost link (the exception is named in the detail).
    (["modbus-exception", "4"], {"plc_read_refused"}),
    (["modbus-exception", "6"], {"plc_read_refused"}),
    (["corrupt-image", "inverse"], {"image_corrupt"}),
    (["corrupt-image", "invalid"], {"status_invalid"}),
    (["corrupt-image", "version"], {"map_version_unknown"}),
    # A door bouncing at 20 Hz: the safety PLC latches the first opening.
    (["chatter", "door", "20"], {"guard_door_open", "safety_reset_required"}),
    (["chatter", "light-curtain", "20"], {"light_curtain_interrupted", "safety_reset_required"}),
]


def _restore(cell: RunningCell) -> None:
    assert cell.mockplc("clear", "--all").returncode == 0
    wait_for(lambda: _reset_if_needed(cell), 10, interval_s=0.1, what="the cell safe again")


def _reset_if_needed(cell: RunningCell) -> bool:
    status = cell.status()
    if status["safety"]["ok"]:
        return True
    if status["safety"]["reasons"] == ["safety_reset_required"] or set(
        status["safety"]["reasons"]
    ) <= {"safety_reset_required", "safe_outputs_off"}:
        cell.mockplc("inject", "safety-reset")
    return False


def _unsafe_with(cell: RunningCell, expected: set[str]) -> Any:
    status = cell.status()
    if not status["safety"]["ok"] and expected & set(status["safety"]["reasons"]):
        return status
    return None


def _fault_id(value: object) -> str | None:
    return " ".join(value) if isinstance(value, list) else None


@pytest.mark.parametrize(("fault", "expected"), SAFETY_FAULTS, ids=_fault_id)
def test_each_safety_fault_is_unsafe_with_a_named_reason(
    shared_cell: RunningCell, fault: list[str], expected: set[str]
) -> None:
    _restore(shared_cell)
    injected = shared_cell.mockplc("inject", *fault)
    assert injected.returncode == 0, injected.stderr
    status = wait_for(lambda: _unsafe_with(shared_cell, expected), 5, what=f"{fault} → {expected}")
    assert status["safety"]["reason_texts"], "every reason comes with words for the operator"
    _restore(shared_cell)


def test_a_modbus_exception_is_named_to_the_operator(shared_cell: RunningCell) -> None:
    _restore(shared_cell)
    assert shared_cell.mockplc("inject", "modbus-exception", "6").returncode == 0
    status = wait_for(
        lambda: _unsafe_with(shared_cell, {"plc_read_refused"}), 5, what="the read refused"
    )
    assert status["safety"]["reason_texts"] == ["PLC refuses the status read"]
    assert "Modbus exception 6 (server device busy)" in status["safety"]["detail"]
    assert status["link"]["up"], "the PLC answers: its link is up"
    _restore(shared_cell)


def test_a_robot_fault_shows_in_the_cell_status_not_as_a_safety_reason(
    shared_cell: RunningCell,
) -> None:
    _restore(shared_cell)
    assert shared_cell.mockplc("inject", "robot-fault", "42").returncode == 0
    status = wait_for(
        lambda: (s := shared_cell.status())["cell"]["robot_mode"] == "fault" and s,
        5,
        what="robot mode fault",
    )
    assert status["safety"]["ok"], "a robot fault is not a safety state"
    _restore(shared_cell)
    wait_for(lambda: shared_cell.status()["cell"]["robot_mode"] != "fault", 5, what="fault gone")


def test_a_chattering_part_sensor_is_cell_status_not_safety(shared_cell: RunningCell) -> None:
    _restore(shared_cell)
    assert shared_cell.mockplc("inject", "chatter", "part-sensor", "20").returncode == 0
    for _ in range(40):
        assert shared_cell.status()["safety"]["ok"]
    _restore(shared_cell)


def test_safety_reset_is_refused_while_the_cause_remains(shared_cell: RunningCell) -> None:
    _restore(shared_cell)
    assert shared_cell.mockplc("inject", "estop").returncode == 0
    wait_for(lambda: _unsafe_with(shared_cell, {"estop"}), 5, what="estop")
    refused = shared_cell.mockplc("inject", "safety-reset")
    assert refused.returncode == 1
    assert "Traceback" not in refused.stderr
    assert not shared_cell.status()["safety"]["ok"]
    _restore(shared_cell)
