"""The runner on a real `cell run --sim` (one per module): a drill that passes with its reaction
times and timeline, one whose expectation cannot hold, and `no_command` against the mock's own
journal. Each run restores the shared cell before and after it."""

from __future__ import annotations

import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from drills._library import library_dir
from drills._model import Drill, NoCommand, SafetyIs
from drills._observe import Recorder
from drills._observe_judge import Verdict, judge_for, judge_throughout, judge_within
from drills._parse import load_drills
from drills._results import DrillResult, Lane, Outcome, RunResult, StepResult
from drills._runner import RunOptions, run_drills
from tests.cell_flow import journal_index, ledger, mock_of
from tests.conftest import RunningCell

pytestmark = pytest.mark.timeout(180)


class Collected:
    """Progress as the runner reports it, kept for the test."""

    def __init__(self) -> None:
        self.steps: list[tuple[str, StepResult]] = []
        self.ended: list[DrillResult] = []
        self.cell: dict[str, Any] = {}

    def run_start(self, drills: Sequence[Drill], cell: dict[str, Any]) -> None:
        self.cell = cell

    def drill_start(self, drill: Drill) -> None:
        pass

    def step(self, drill: Drill, result: StepResult) -> None:
        self.steps.append((drill.name, result))

    def drill_end(self, result: DrillResult) -> None:
        self.ended.append(result)


def drill_file(folder: Path, name: str, body: str) -> Drill:
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\ndescription = "a test drill"\n{body}')
    [drill] = load_drills([path])
    return drill


async def run_on(cell: RunningCell, drills: list[Drill]) -> tuple[RunResult, Collected]:
    progress = Collected()
    options = RunOptions(cell_url=cell.base_url, state_dir=Path(cell.settings.state_dir))
    return await run_drills(drills, options, progress), progress


def step(result: DrillResult, index: int) -> StepResult:
    return next(s for s in result.steps if s.index == index)


async def test_estop_mid_cycle_passes_with_reaction_times_and_a_timeline(
    shared_cell: RunningCell,
) -> None:
    [drill] = load_drills([library_dir() / "estop-mid-cycle.toml"])
    started = time.monotonic()
    run, progress = await run_on(shared_cell, [drill])
    took_s = time.monotonic() - started
    [result] = run.drills
    assert result.outcome is Outcome.PASSED, [(s.summary, s.message) for s in result.steps]
    assert run.passed and run.cell["url"] == shared_cell.base_url and not run.cell["fresh"]
    # One progress line per step, as each ended.
    assert [s.index for _, s in progress.steps] == [s.index for s in drill.steps]

    safety = step(result, 2)
    assert safety.kind == "expect.safety" and safety.outcome is Outcome.PASSED
    assert safety.cause == "inject estop (step 1)"
    assert safety.reaction_ms is not None and 0 <= safety.reaction_ms <= 1000
    assert safety.observed is not None and safety.observed["ok"] is False
    assert "estop" in safety.observed["reasons"]
    assert safety.message.startswith("inject estop (step 1) → safety NOT OK")
    robot = step(result, 3)
    assert robot.observed == {"mode": "safety-stop"} and robot.reaction_ms is not None
    quiet = step(result, 7)
    assert quiet.kind == "expect.no_command" and quiet.outcome is Outcome.PASSED

    lanes: dict[Lane, list[str]] = {}
    for event in result.timeline:
        lanes.setdefault(event.lane, []).append(event.label)
    # The setup's start as the mock journalled it, the trip on both faces, the job suspended.
    assert "START OK" in lanes[Lane.COMMAND]
    assert "safety-stop" in lanes[Lane.ROBOT] and "running" in lanes[Lane.ROBOT]
    assert any(label.startswith("NOT OK: estop") for label in lanes[Lane.SAFETY])
    assert any("ESTOP_OK off" in label for label in lanes[Lane.SAFETY])
    assert "J1 Interrupted/Suspended" in lanes[Lane.JOB]
    assert any(label.endswith("Interrupted/Suspended") for label in lanes[Lane.JOB])
    assert any(label.startswith("safety.estop") for label in lanes[Lane.ALARM])
    times = [e.t_ms for e in result.timeline]
    assert times == sorted(times)

    assert result.ledger is not None and result.ledger.verified
    assert result.ledger.entries > 0 and result.ledger.first_seq is not None
    print(
        f"\nestop-mid-cycle on the shared cell: drill {result.duration_ms / 1000:.2f} s, "
        f"run with restores {took_s:.2f} s; safety {safety.reaction_ms} ms, "
        f"robot {robot.reaction_ms} ms"
    )


async def test_an_expectation_that_cannot_hold_fails_with_what_was_seen(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    drill = drill_file(
        tmp_path,
        "ended-while-estop",
        """
[setup]
job = { id = "J1", program = 1, runs = 50 }

[[steps]]
inject = "estop"

[[steps]]
expect.job = { id = "J1", state = "Ended" }
within_ms = 800

[[steps]]
expect.safety = { ok = false }
""",
    )
    run, _ = await run_on(shared_cell, [drill])
    [result] = run.drills
    assert result.outcome is Outcome.FAILED and not run.passed
    failed = step(result, 2)
    assert failed.outcome is Outcome.FAILED
    assert failed.expected == {"id": "J1", "state": "Ended"}
    assert failed.observed == {"id": "J1", "state": "Interrupted", "substate": "Suspended"}
    assert failed.limit_ms == 800 and failed.reaction_ms is None
    assert failed.message == (
        "not within 800 ms of inject estop (step 1): last seen job J1 Interrupted/Suspended"
    )
    # The verdict comes when the limit has passed, not before.
    assert failed.ended_ms - step(result, 1).started_ms >= 800
    assert step(result, 3).outcome is Outcome.SKIPPED


async def test_no_command_fails_when_a_command_reached_the_mock(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    drill = drill_file(
        tmp_path,
        "approve-sends-commands",
        """
[[steps]]
job = { id = "J1", program = 1, runs = 50 }

[[steps]]
approve = "op2"

[[steps]]
expect.no_command = true
within_ms = 2000
""",
    )
    mock = mock_of(shared_cell)
    before = journal_index(mock)
    run, _ = await run_on(shared_cell, [drill])
    [result] = run.drills
    assert result.outcome is Outcome.FAILED
    verdict = step(result, 3)
    assert verdict.observed is not None
    # It fails at the first command: the program selection the approval sent.
    assert verdict.observed["commands"][0] == "SELECT_PROGRAM OK", verdict
    assert verdict.observed["cmd_seq"] > verdict.observed["cmd_seq_before"]
    assert "the mock executed: SELECT_PROGRAM OK" in verdict.message
    # What the runner saw is what the mock itself journalled.
    journal = [e for e in mock.journal(since=before) if e["source"] == "supervisor"]
    assert [e["command_name"] for e in journal][:2] == ["SELECT_PROGRAM", "START"]
    assert journal[0]["seq"] == verdict.observed["cmd_seq_before"] + 1
    assert verdict.observed["cmd_seq"] in [e["seq"] for e in journal]


async def test_no_command_passes_when_nothing_reached_the_mock(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    drill = drill_file(
        tmp_path,
        "estop-while-idle",
        """
[[steps]]
inject = "estop"
args = { circuit = 2 }

[[steps]]
expect.safety = { ok = false }

[[steps]]
expect.no_command = true
for_ms = 600

[[steps]]
clear = "estop"

[[steps]]
inject = "safety-reset"

[[steps]]
expect.safety = { ok = true }
""",
    )
    mock = mock_of(shared_cell)
    before = journal_index(mock)
    run, _ = await run_on(shared_cell, [drill])
    [result] = run.drills
    assert result.outcome is Outcome.PASSED, [(s.summary, s.message) for s in result.steps]
    quiet = step(result, 3)
    assert quiet.observed is not None and quiet.observed["commands"] == []
    assert quiet.ended_ms - quiet.started_ms >= 600
    # The mock's own journal agrees: nothing was executed within the window.
    t0_ns = int(datetime.fromisoformat(result.started_at).timestamp() * 1e9)
    window = (t0_ns + quiet.started_ms * 1e6, t0_ns + quiet.ended_ms * 1e6)
    executed = [e["wall_time_ns"] for e in mock.journal(since=before)]
    assert not [t for t in executed if window[0] <= t <= window[1]], executed


async def test_a_mes_job_is_followed_over_opc_ua(shared_cell: RunningCell, tmp_path: Path) -> None:
    drill = drill_file(
        tmp_path,
        "mes-job-interrupted",
        """
[[steps]]
mes = { call = "StoreAndStart", job = { id = "M1", program = 1, runs = 50 } }

[[steps]]
expect.opcua_event = { job = "M1", state = "AllowedToStart" }

[[steps]]
expect.approval = { state = "pending" }

[[steps]]
approve = "op2"

[[steps]]
expect.opcua_event = { job = "M1", state = "Running" }
within_ms = 5000

[[steps]]
inject = "estop"

[[steps]]
expect.opcua_event = { job = "M1", state = "Interrupted" }
within_ms = 2000

[[steps]]
text = "a start the MES asks for now is not accepted: the job is not allowed to start"
mes = { call = "Start", job = { id = "M1" } }
""",
    )
    run, _ = await run_on(shared_cell, [drill])
    [result] = run.drills
    done, passed = Outcome.DONE, Outcome.PASSED
    assert [s.outcome for s in result.steps][:7] == [
        done,
        passed,
        passed,
        done,
        passed,
        done,
        passed,
    ]
    pending = step(result, 3)
    assert pending.observed is not None and pending.observed["action"] == "run_program"
    # A call the MES interface does not accept is the step's error, with its ReturnStatus.
    refused = step(result, 8)
    assert refused.outcome is Outcome.ERROR and "ReturnStatus" in refused.message
    assert result.outcome is Outcome.ERROR
    opcua = [e.label for e in result.timeline if e.lane is Lane.OPCUA]
    assert opcua[0] == "MES connected" and opcua[-1] == "MES disconnected"
    assert any(label.endswith(" Interrupted") for label in opcua)


async def test_kill_sigkills_one_service_and_the_cell_is_restored_after(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    drill = drill_file(
        tmp_path,
        "kill-alarms",
        """
[[steps]]
kill = "alarms"

[[steps]]
expect.ledger = { action = "service.crash" }
within_ms = 5000
""",
    )
    before = shared_cell.run_info()["services"]["alarms"]  # type: ignore[index]
    run, _ = await run_on(shared_cell, [drill])
    [result] = run.drills
    assert result.outcome is Outcome.PASSED, [(s.summary, s.message) for s in result.steps]
    assert step(result, 1).message == (
        f"SIGKILL to alarms (pid {before['pid']}, generation {before['generation']})"
    )
    # The run restored the cell after the drill: the launcher's new alarm service is up.
    after = shared_cell.run_info()["services"]["alarms"]  # type: ignore[index]
    assert after["up"] and after["pid"] != before["pid"]
    assert after["generation"] == before["generation"] + 1


async def test_a_drill_runs_while_a_person_holds_the_control_seat(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    drill = drill_file(
        tmp_path,
        "seat-held",
        """
[setup]
job = { id = "J1", program = 1, runs = 50 }

[[steps]]
expect.job = { id = "J1", state = "Running" }
""",
    )
    # The person who started the drill from the console holds the seat; op2 may not take it.
    person = shared_cell.client("op1", "op1-sim")
    try:
        assert person.post("/api/seat/take").status_code == 200
        run, _ = await run_on(shared_cell, [drill])
    finally:
        person.post("/api/seat/release")
        person.close()
    [result] = run.drills
    assert result.outcome is Outcome.PASSED, result.message
    # A supervisor freed the seat for the signature, and the ledger says so.
    assert result.ledger is not None and result.ledger.first_seq is not None
    taken_over = [
        (r.person, r.action)
        for r in ledger(shared_cell)
        if r.seq >= result.ledger.first_seq and r.action.startswith("seat.take")
    ]
    assert ("sup1", "seat.take_over") in taken_over, taken_over


# -- the timing rules on a record built by hand, with a clock the test moves ----------------


class StepClock:
    """A monotonic clock that stands still until the test moves it."""

    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def monotonic_ns(self) -> int:
        return self.now_ns

    def wall_ns(self) -> int:
        return 1_800_000_000_000_000_000 + self.now_ns

    def at_ms(self, t_ms: float) -> int:
        return 1_000_000_000 + int(t_ms * 1e6)


def safety_record(samples: list[tuple[float, bool]]) -> tuple[Any, StepClock]:
    clock = StepClock()
    recorder = Recorder(clock)
    record = recorder.begin()
    for t_ms, ok in samples:
        record.add(
            "status", {"safety": {"ok": ok, "reasons": [] if ok else ["estop"]}}, clock.at_ms(t_ms)
        )
    return record, clock


def test_within_passes_at_the_first_look_that_holds_and_times_it_from_the_cause() -> None:
    record, _ = safety_record([(0, True), (100, True), (130, False), (400, True)])
    judge = judge_for(SafetyIs(ok=False), lambda local: local)
    verdict = judge_within(judge, record, cause_ms=100, limit_ms=1000, now_ms=150)
    assert verdict == Verdict(True, 130, {"ok": False, "reasons": ["estop"]})
    # Looked at before it happened: not decided yet, the limit has not passed.
    early = judge_within(judge, record, cause_ms=50, limit_ms=1000, now_ms=120)
    assert early.passed is None
    # The value at the cause's start counts (it was already so), at 0 ms.
    held = judge_within(judge, record, cause_ms=200, limit_ms=100, now_ms=250)
    assert held.passed is True and held.at_ms == 200


def test_within_fails_once_the_limit_passed_with_the_last_value() -> None:
    record, _ = safety_record([(0, True), (50, True)])
    judge = judge_for(SafetyIs(ok=False), lambda local: local)
    assert judge_within(judge, record, 10, 500, now_ms=509).passed is None
    verdict = judge_within(judge, record, 10, 500, now_ms=510)
    assert verdict == Verdict(False, 510, {"ok": True, "reasons": []})


def test_for_ms_fails_at_the_first_look_that_does_not_hold() -> None:
    record, _ = safety_record([(0, False), (300, True), (320, False)])
    judge = judge_for(SafetyIs(ok=False), lambda local: local)
    assert judge_throughout(judge, record, 100, 500, now_ms=250).passed is None
    verdict = judge_throughout(judge, record, 100, 500, now_ms=700)
    assert verdict == Verdict(False, 300, {"ok": True, "reasons": []})
    assert judge_throughout(judge, record, 330, 300, now_ms=700).passed is True


def test_no_command_counts_supervisor_entries_in_its_window_only() -> None:
    clock = StepClock()
    record = Recorder(clock).begin()
    mock = {"SAFETY_STATUS": 0, "ROBOT_MODE": 2, "CMD_SEQ": 5, "STOP_CAUSE": 0}
    record.add("mock", mock, clock.at_ms(0))
    local = {"source": "local", "command_name": "START", "result": "OK"}
    record.add("journal", local, clock.at_ms(200))  # a hand start at the panel
    judge = judge_for(NoCommand(), lambda local_id: local_id)
    assert judge_throughout(judge, record, 100, 500, now_ms=700).passed is True
    supervisor = {"source": "supervisor", "command_name": "STOP", "result": "OK"}
    record.add("journal", supervisor, clock.at_ms(400))
    record.add("mock", {**mock, "CMD_SEQ": 6}, clock.at_ms(410))
    # The entry is waited for a moment (it is read a little after it happened).
    assert judge_throughout(judge, record, 100, 500, now_ms=420).passed is None
    verdict = judge_throughout(judge, record, 100, 500, now_ms=700)
    assert verdict.passed is False and verdict.at_ms == 400
    assert verdict.observed == {"cmd_seq_before": 5, "cmd_seq": 6, "commands": ["STOP OK"]}
