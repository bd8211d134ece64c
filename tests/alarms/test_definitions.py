"""The shipped alarm table: every safety reason has a row, and sites can override behaviour."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from alarms._definitions import DEFINITIONS, apply_overrides
from cell import AlarmPriority, CellMode, SafetyReason, load_settings


def test_every_safety_reason_has_an_alarm_with_words_and_an_action() -> None:
    keys = {d.key for d in DEFINITIONS}
    assert {f"safety.{r.value}" for r in SafetyReason} <= keys
    assert len(keys) == len(DEFINITIONS)
    assert all(d.text and d.action for d in DEFINITIONS)


def test_trips_are_latched_at_the_right_priority() -> None:
    by_key = {d.key: d for d in DEFINITIONS}
    for key in ("safety.estop", "safety.safety_plc_fault"):
        assert by_key[key].priority is AlarmPriority.CRITICAL and by_key[key].latched
    for key in ("safety.guard_door_open", "safety.light_curtain_interrupted"):
        assert by_key[key].priority is AlarmPriority.HIGH and by_key[key].latched
    assert by_key["safety.link_down"].priority is AlarmPriority.HIGH
    assert by_key["safety.safety_reset_required"].priority is AlarmPriority.MEDIUM
    assert {"robot.fault", "cell.program_select_refused", "cell.comm_watchdog_lost"} <= set(by_key)


def test_overrides_change_behaviour_and_refuse_unknown_names() -> None:
    changed = apply_overrides(
        DEFINITIONS,
        {"safety.muting_active": {"priority": "medium", "suppressed_in_modes": ["t1"]}},
    )
    muting = next(d for d in changed if d.key == "safety.muting_active")
    assert muting.priority is AlarmPriority.MEDIUM
    assert muting.suppressed_in_modes == frozenset({CellMode.T1})
    with pytest.raises(ValueError, match="do not exist"):
        apply_overrides(DEFINITIONS, {"no.such": {"priority": "low"}})
    with pytest.raises(ValueError, match="cannot be overridden"):
        apply_overrides(DEFINITIONS, {"safety.estop": {"condition": "x"}})
    with pytest.raises(ValueError, match="bad on_delay_s"):
        apply_overrides(DEFINITIONS, {"safety.estop": {"on_delay_s": -1}})


def test_config_file_overrides_reach_the_definitions(tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    config.write_text('[alarms.overrides."safety.guard_door_open"]\npriority = "medium"\n')
    settings = load_settings(config, {})
    overrides = json.loads(settings.alarm_overrides_json)
    changed = {d.key: d for d in apply_overrides(DEFINITIONS, overrides)}
    assert changed["safety.guard_door_open"].priority is AlarmPriority.MEDIUM


def test_a_config_override_of_an_unknown_alarm_is_refused(tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    config.write_text('[alarms.overrides."no.such.alarm"]\npriority = "low"\n')
    overrides = json.loads(load_settings(config, {}).alarm_overrides_json)
    with pytest.raises(ValueError, match=r"no\.such\.alarm"):
        apply_overrides(DEFINITIONS, overrides)


def test_a_corrupt_image_does_not_raise_the_watchdog_alarm_it_is_not_about() -> None:
    from alarms._definitions import AlarmInputs
    from tests.alarms.alarm_support import running_status, snapshot

    watchdog = next(d for d in DEFINITIONS if d.key == "cell.comm_watchdog_lost")
    corrupt = running_status(known=False, comm_watchdog_ok=False)  # fields unknown: all zero
    assert not watchdog.condition(AlarmInputs(snapshot(SafetyReason.IMAGE_CORRUPT), corrupt))
    lost = running_status(comm_watchdog_ok=False)  # a trusted image that shows the bit down
    assert watchdog.condition(AlarmInputs(snapshot(), lost))


def test_switching_to_manual_mode_raises_an_alarm_naming_the_mode() -> None:
    from alarms._definitions import AlarmInputs
    from tests.alarms.alarm_support import running_status, snapshot

    manual = next(d for d in DEFINITIONS if d.key == "cell.manual_mode")
    inputs = AlarmInputs(snapshot(mode=CellMode.T1), running_status())
    assert manual.condition(inputs) and manual.detail(inputs) == "T1"
    assert not manual.condition(AlarmInputs(snapshot(), running_status()))


def test_a_restart_alarm_names_the_services_that_restarted() -> None:
    from alarms._definitions import AlarmInputs
    from tests.alarms.alarm_support import running_status, snapshot

    restarted = next(d for d in DEFINITIONS if d.key == "supervisor.service_restarted")
    events = frozenset(
        {
            "supervisor.service_restarted",
            "supervisor.service_restarted:jobs",
            "supervisor.service_restarted:gateways.plc",
        }
    )
    inputs = AlarmInputs(snapshot(), running_status(), events)
    assert restarted.condition(inputs) and restarted.detail(inputs) == "gateways.plc, jobs"
