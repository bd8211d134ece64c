"""Drill runs built by hand for the report tests: a passing e-stop drill, a failing power-loss
drill, a drill that could not run. Shaped like what the runner leaves behind, no cell needed."""

from __future__ import annotations

from drills._results import (
    DrillResult,
    Lane,
    LedgerRange,
    Outcome,
    RunResult,
    StepResult,
    TimelineEvent,
)

XSS = "<script>alert(1)</script>"


def _ev(t_ms: float, lane: Lane, label: str, **detail: object) -> TimelineEvent:
    return TimelineEvent(t_ms=t_ms, lane=lane, label=label, detail=dict(detail))


def estop_drill() -> DrillResult:
    """E-stop mid-cycle: every expectation holds; ~30 events over ~2 s."""
    steps = (
        StepResult(1, 14, "inject", "inject estop circuit=0", Outcome.DONE, 120.0, 126.5),
        StepResult(
            2,
            18,
            "expect.safety",
            "expect safety ok=false within 1000 ms",
            Outcome.PASSED,
            126.5,
            134.0,
            expected={"ok": False},
            observed={"ok": False, "reasons": ["estop"]},
            reaction_ms=14.0,
            limit_ms=1000,
            cause="inject estop",
        ),
        StepResult(
            3,
            22,
            "expect.robot",
            "expect robot mode=safety-stop within 500 ms",
            Outcome.PASSED,
            134.0,
            142.0,
            expected={"mode": "safety-stop"},
            observed={"mode": "safety-stop"},
            reaction_ms=21.6,
            limit_ms=500,
            cause="inject estop",
        ),
        StepResult(
            4,
            26,
            "expect.alarm",
            "expect alarm estop_tripped active=true latched=true within 1000 ms",
            Outcome.PASSED,
            142.0,
            190.0,
            expected={"key": "estop_tripped", "active": True},
            observed={"key": "estop_tripped", "state": "UNACK", "latched": True},
            reaction_ms=61.0,
            limit_ms=1000,
            cause="inject estop",
        ),
        StepResult(
            5,
            30,
            "expect.job",
            "expect job j1 state=Interrupted within 2000 ms",
            Outcome.PASSED,
            190.0,
            460.0,
            expected={"state": "Interrupted"},
            observed={"state": "Interrupted", "substate": "Held"},
            reaction_ms=340.0,
            limit_ms=2000,
            cause="inject estop",
            message="inject estop → job j1 Interrupted/Held in 340 ms; limit 2000 ms",
        ),
        StepResult(
            6,
            34,
            "expect.no_command",
            "expect no_command throughout 500 ms",
            Outcome.PASSED,
            460.0,
            961.0,
            expected={},
            observed={"cmd_seq": 41},
            limit_ms=500,
            cause="inject estop",
        ),
        StepResult(
            7,
            38,
            "job_call",
            "job_call j1 resume as op1",
            Outcome.DONE,
            961.0,
            980.0,
            message="refused by safety: SAFETY NOT OK (estop)",
        ),
        StepResult(
            8,
            42,
            "expect.approval",
            "expect approval state=failed within 1000 ms",
            Outcome.PASSED,
            980.0,
            1010.0,
            expected={"state": "failed"},
            observed={"state": "failed", "refusal": "safety not ok"},
            reaction_ms=23.0,
            limit_ms=1000,
            cause="job_call j1 resume (step 7)",
        ),
        StepResult(9, 46, "clear", "clear estop", Outcome.DONE, 1200.0, 1204.0),
        StepResult(
            10,
            50,
            "expect.safety",
            "expect safety ok=true within 1000 ms",
            Outcome.PASSED,
            1204.0,
            1230.0,
            expected={"ok": True},
            observed={"ok": True, "reasons": []},
            reaction_ms=18.0,
            limit_ms=1000,
            cause="clear estop",
        ),
        StepResult(
            11, 54, "reset_alarm", "reset_alarm estop_tripped as sup1", Outcome.DONE, 1500.0, 1530.0
        ),
        StepResult(
            12,
            58,
            "expect.alarm",
            "expect alarm estop_tripped active=false within 1000 ms",
            Outcome.PASSED,
            1530.0,
            1580.0,
            expected={"key": "estop_tripped", "active": False},
            observed={"key": "estop_tripped", "active": False},
            reaction_ms=72.0,
            limit_ms=1000,
            cause="reset_alarm estop_tripped",
        ),
    )
    s, r, c, a, j, p, o, st = (
        Lane.SAFETY,
        Lane.ROBOT,
        Lane.COMMAND,
        Lane.ALARM,
        Lane.JOB,
        Lane.APPROVAL,
        Lane.OPCUA,
        Lane.STEP,
    )
    timeline = (
        _ev(0.0, s, "OK", revision=812),
        _ev(0.0, r, "running", robot_mode=3),
        _ev(0.0, j, "Running", job="j1-7f3a"),
        _ev(40.0, c, "HEARTBEAT", cmd_seq=40),
        _ev(120.0, st, "inject estop"),
        _ev(124.0, s, "SAFETY_STATUS 0x0e", bits="estop_ok=0"),
        _ev(134.0, s, "NOT OK", reasons=["estop"], revision=813),
        _ev(141.6, r, "safety-stop", robot_mode=6),
        _ev(142.0, st, "safety ok=false held"),
        _ev(150.0, c, "HOLD", cmd_seq=41, result="executed"),
        _ev(181.0, a, "estop_tripped raised", priority=1, first_out=True),
        _ev(190.0, a, "robot_stopped raised", priority=2, first_out=False),
        _ev(460.0, j, "Interrupted/Held", job="j1-7f3a"),
        _ev(470.0, o, "j1 Interrupted", source="JobOrderStatus"),
        _ev(961.0, st, "job_call j1 resume"),
        _ev(968.0, p, "resume pending", approval=55),
        _ev(985.0, c, "RESUME refused (2)", result=2, reason="safety not ok"),
        _ev(1003.0, p, "resume failed", approval=55),
        _ev(1200.0, st, "clear estop"),
        _ev(1203.0, s, "SAFETY_STATUS 0x0f", bits="all ok"),
        _ev(1222.0, s, "OK", reasons=[], revision=814),
        _ev(1224.0, r, "held", robot_mode=4),
        _ev(1230.0, a, "robot_stopped cleared"),
        _ev(1300.0, a, "estop_tripped acknowledged", user="op1"),
        _ev(1500.0, st, "reset_alarm estop_tripped"),
        _ev(1572.0, a, "estop_tripped reset", user="sup1"),
        _ev(1602.0, a, "estop_tripped cleared"),
        _ev(1700.0, c, "HEARTBEAT", cmd_seq=42),
        _ev(1800.0, j, "Interrupted/Held", job="j1-7f3a", note="awaits resume"),
        _ev(1950.0, o, "j1 status read", source="poll"),
    )
    return DrillResult(
        name="estop-mid-cycle",
        file="drills/library/estop-mid-cycle.toml",
        description="An e-stop mid-cycle: the console shows SAFETY NOT OK, the robot stops, the "
        "job is Interrupted, resume is refused until the e-stop is cleared and reset.",
        started_at="2026-12-18T14:25:02.125000+00:00",
        duration_ms=2004.5,
        outcome=Outcome.PASSED,
        steps=steps,
        timeline=timeline,
        ledger=LedgerRange(1201, 1234, 34, True, ""),
    )


def power_loss_drill() -> DrillResult:
    """A drill whose expectation cannot hold: the job was to be Ended, it is Interrupted."""
    steps = (
        StepResult(1, 10, "inject", "inject link_drop", Outcome.DONE, 50.0, 55.0),
        StepResult(
            2,
            13,
            "expect.safety",
            "expect safety ok=false within 1000 ms",
            Outcome.PASSED,
            55.0,
            300.0,
            expected={"ok": False},
            observed={"ok": False, "reasons": ["link"]},
            reaction_ms=240.0,
            limit_ms=1000,
            cause="inject link_drop",
        ),
        StepResult(
            3,
            16,
            "expect.job",
            "expect job j2 state=Ended within 1500 ms",
            Outcome.FAILED,
            300.0,
            1550.0,
            expected={"state": "Ended"},
            observed={"state": "Interrupted", "substate": "Suspended", "runs_completed": 2},
            limit_ms=1500,
            cause="inject link_drop",
            message="job j2 is Interrupted/Suspended, not Ended, 1500 ms after inject link_drop",
        ),
        StepResult(4, 20, "clear", "clear link_drop", Outcome.SKIPPED, 1550.0, 1550.0),
    )
    timeline = (
        _ev(0.0, Lane.SAFETY, "OK"),
        _ev(0.0, Lane.JOB, "Running", job="j2-7f3a"),
        _ev(50.0, Lane.STEP, "inject link_drop"),
        _ev(290.0, Lane.SAFETY, "NOT OK", reasons=["link"]),
        _ev(295.0, Lane.ALARM, "plc_link_lost raised"),
        _ev(310.0, Lane.ROBOT, "disconnected"),
        _ev(420.0, Lane.JOB, "Interrupted/Suspended", job="j2-7f3a"),
        _ev(1550.0, Lane.STEP, "expect job j2 failed"),
    )
    return DrillResult(
        name="power-loss-ends-job",
        file="drills/library/power-loss.toml",
        description="The PLC link drops mid-cycle; the job should end (it cannot: it suspends).",
        started_at="2026-12-18T14:25:05.500000+00:00",
        duration_ms=1562.0,
        outcome=Outcome.FAILED,
        steps=steps,
        timeline=timeline,
        ledger=LedgerRange(1235, 1241, 7, False, "entry 1239: MAC does not match"),
    )


def error_drill() -> DrillResult:
    """A drill that could not run (setup failed); its description tries to inject a script."""
    return DrillResult(
        name="kill-plc-gateway",
        file="drills/library/kill-gateway.toml",
        description=f'Kill the PLC gateway {XSS} & see "restart" <b>bold</b>',
        started_at="2026-12-18T14:25:07.100000+00:00",
        duration_ms=10012.0,
        outcome=Outcome.ERROR,
        steps=(StepResult(1, 9, "kill", "kill gateways.plc", Outcome.SKIPPED, 10012.0, 10012.0),),
        timeline=(
            _ev(0.0, Lane.STEP, "setup: job j3 created"),
            _ev(30.0, Lane.APPROVAL, "start pending", approval=56),
            _ev(10010.0, Lane.STEP, f"setup gave up {XSS}"),
        ),
        ledger=None,
        message="setup: job j3 was not seen Running within 10 s (it stayed AllowedToStart)",
    )


def sample_run() -> RunResult:
    """The three drills as one `cell drill run` against a fresh simulated cell."""
    return RunResult(
        started_at="2026-12-18T14:25:01.900000+00:00",
        finished_at="2026-12-18T14:25:17.200000+00:00",
        cell={
            "url": "http://127.0.0.1:8080",
            "fresh": True,
            "plc_protocol": "modbus",
            "version": "0.9.0",
        },
        drills=(estop_drill(), power_loss_drill(), error_drill()),
    )
