"""Fault arguments as the command line and the control protocol give them, and their effects."""

from __future__ import annotations

from pathlib import Path

import pytest

from drills import DrillFileError, load_drill
from drills._model import Inject
from mockplc import FAULT_SPECS, FaultError, FaultKind, OperatingMode, PartSensor
from mockplc._faultargs import args_from_words, fault_spec, parse_fault_args
from mockplc._faults import FaultState


def test_every_kind_has_a_spec() -> None:
    assert {spec.kind for spec in FAULT_SPECS} == set(FaultKind)


@pytest.mark.parametrize(
    ("kind", "words", "expected"),
    [
        ("estop", [], {"circuit": 0}),
        ("estop", ["2"], {"circuit": 2}),
        ("guard-open", ["door=1"], {"door": 1}),
        ("latency", ["200"], {"latency_ms": 200}),
        ("modbus-exception", ["6"], {"code": 6}),
        ("chatter", ["door", "20"], {"signal": "door", "frequency_hz": 20.0}),
        ("chatter", ["part-sensor"], {"signal": "part-sensor", "frequency_hz": 10}),
        ("robot-fault", ["42"], {"code": 42}),
        ("corrupt-image", [], {"variant": "inverse"}),
        ("corrupt-image", ["VERSION"], {"variant": "version"}),
        ("mode", ["t1"], {"mode": "t1"}),
        ("safety-reset", [], {}),
        ("truncate", [], {"cut_bytes": 4}),
        ("local-start", [], {}),  # the mock chooses: the program selected then, else 1
        ("local-start", ["3"], {"program": 3}),
        ("local-start", ["program=5"], {"program": 5}),
        ("drive-emcy", ["gripper", "code=0x2310"], {"drive": "gripper", "code": 0x2310}),
        ("drive-emcy", ["conveyor", "8976"], {"drive": "conveyor", "code": 0x2310}),
        ("drive-emcy", ["drive=GRIPPER", "code=0xFF01"], {"drive": "gripper", "code": 0xFF01}),
        ("drive-fault", ["conveyor"], {"drive": "conveyor"}),
        ("drive-heartbeat-loss", ["drive=gripper"], {"drive": "gripper"}),
        ("drive-missing", ["conveyor"], {"drive": "conveyor"}),
    ],
)
def test_command_line_words_become_named_arguments(
    kind: str, words: list[str], expected: dict[str, object]
) -> None:
    assert args_from_words(kind, words) == expected


@pytest.mark.parametrize(
    ("kind", "words", "message"),
    [
        ("bogus", [], "unknown fault kind 'bogus'"),
        ("latency", [], "missing argument latency_ms"),
        ("latency", ["fast"], "must be an integer"),
        ("latency", ["0"], "must be in 1..60000"),
        ("estop", ["3"], "must be in 0..2"),
        ("modbus-exception", ["9"], "must be one of"),
        ("chatter", ["window", "5"], "must be one of door, part-sensor, light-curtain"),
        ("chatter", ["door", "500"], "must be in 0.1..50"),
        ("mode", ["t3"], "must be one of auto, t1, t2"),
        ("light-curtain", ["1"], "too many arguments"),
        ("estop", ["speed=3"], "unknown argument 'speed'"),
        ("local-start", ["0"], "must be in 1..6"),
        ("local-start", ["1", "2"], "too many arguments"),
        ("drive-emcy", ["gripper"], "missing argument code"),
        ("drive-emcy", ["gripper", "code=0"], "must be in 1..65535"),
        ("drive-emcy", ["gripper", "code=0x10000"], "must be in 1..65535"),
        ("drive-emcy", ["gripper", "code=zz"], "must be an integer"),
        ("drive-emcy", ["belt", "code=0x2310"], "must be one of conveyor, gripper"),
        ("drive-missing", [], "missing argument drive"),
        ("drive-fault", ["robot"], "must be one of conveyor, gripper"),
    ],
)
def test_bad_arguments_are_refused_with_the_reason(
    kind: str, words: list[str], message: str
) -> None:
    with pytest.raises(FaultError, match=message):
        args_from_words(kind, words)


def test_json_arguments_are_typed() -> None:
    assert parse_fault_args("latency", {"latency_ms": 150})[1] == {"latency_ms": 150}
    with pytest.raises(FaultError, match="must be an integer"):
        parse_fault_args("latency", {"latency_ms": True})
    with pytest.raises(FaultError, match="must be a string"):
        parse_fault_args("mode", {"mode": 1})


def test_estops_and_doors_add_up_and_clear_together() -> None:
    faults = FaultState()
    for circuit in (0, 2):
        faults.activate(fault_spec("estop"), {"circuit": circuit}, 0.0)
    faults.activate(fault_spec("guard-open"), {"door": 1}, 0.0)
    inputs = faults.field_inputs(0.0)
    assert inputs.estop_circuits_healthy == 0b010
    assert inputs.guard_doors_closed == 0b01
    assert faults.clear(FaultKind.ESTOP)
    assert faults.field_inputs(0.0).estop_circuits_healthy == 0b111
    assert not faults.clear(FaultKind.ESTOP)
    assert faults.clear_all() == (FaultKind.GUARD_OPEN,)


def test_chatter_toggles_at_the_given_frequency() -> None:
    faults = FaultState()
    faults.activate(fault_spec("chatter"), {"signal": "part-sensor", "frequency_hz": 10}, 5.0)
    # 10 Hz: 50 ms per half period, toggled in the first one so the effect is immediate.
    flips = [faults.field_inputs(5.0 + t_s).part_sensor_flip for t_s in (0.0, 0.06, 0.11, 0.16)]
    assert flips == [PartSensor.INFEED, 0, PartSensor.INFEED, 0]
    assert faults.field_inputs(5.0).chattering == ()  # not a safety signal


def test_door_chatter_is_a_safety_signal() -> None:
    faults = FaultState()
    faults.activate(fault_spec("chatter"), {"signal": "door", "frequency_hz": 20}, 0.0)
    assert faults.field_inputs(0.0).guard_doors_closed == 0b10
    assert faults.field_inputs(0.03).guard_doors_closed == 0b11
    assert faults.field_inputs(0.03).chattering == ("door",)


def test_link_image_and_mode_faults() -> None:
    faults = FaultState()
    faults.activate(fault_spec("latency"), {"latency_ms": 250}, 0.0)
    faults.activate(fault_spec("modbus-exception"), {"code": 4}, 0.0)
    faults.activate(fault_spec("corrupt-image"), {"variant": "invalid"}, 0.0)
    faults.activate(fault_spec("corrupt-image"), {"variant": "version"}, 0.0)
    faults.activate(fault_spec("mode"), {"mode": "t2"}, 0.0)
    link = faults.link_faults()
    assert link.latency_s == 0.25 and link.exception_code == 4 and not link.link_down
    image = faults.image_faults()
    assert image.status_invalid and image.wrong_map_version and not image.inverse_mismatch
    assert faults.field_inputs(0.0).operating_mode is OperatingMode.T2


def test_light_curtain_chatter_interrupts_the_curtain() -> None:
    faults = FaultState()
    faults.activate(fault_spec("chatter"), {"signal": "light-curtain", "frequency_hz": 5}, 0.0)
    assert not faults.field_inputs(0.05).light_curtain_clear
    assert faults.field_inputs(0.15).light_curtain_clear
    assert faults.field_inputs(0.15).chattering == ("light-curtain",)


def test_drive_faults_are_kept_per_drive() -> None:
    state = FaultState()
    for drive in ("conveyor", "gripper"):
        spec, args = parse_fault_args("drive-missing", {"drive": drive})
        state.activate(spec, args, 1.0)
    assert sorted(str(f.args["drive"]) for f in state.active()) == ["conveyor", "gripper"]
    assert state.clear(FaultKind.DRIVE_MISSING)
    assert state.active() == ()


def test_a_drill_file_takes_the_drive_faults(tmp_path: Path) -> None:
    path = tmp_path / "drive.toml"
    path.write_text(
        'name = "gripper overcurrent"\ndescription = "EMCY from the gripper"\n'
        '[[steps]]\ninject = "drive-emcy"\nargs = { drive = "gripper", code = 0x2310 }\n'
        '[[steps]]\nclear = "drive-emcy"\n'
    )
    inject = load_drill(path).steps[0].does
    assert isinstance(inject, Inject)
    assert (inject.kind, dict(inject.args)) == ("drive-emcy", {"drive": "gripper", "code": 0x2310})
    path.write_text(path.read_text().replace('"gripper"', '"belt"'))
    with pytest.raises(DrillFileError, match="must be one of conveyor, gripper"):
        load_drill(path)
