"""Drill files: good ones become the exact model values; bad ones are refused, each problem with
the file, line and dotted key an engineer has to fix, before anything runs."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from drills._library import library, library_dir
from drills._model import (
    Action,
    AlarmIs,
    ApprovalIs,
    Approve,
    Clear,
    ConsoleShows,
    CreateJob,
    Drill,
    DrillFileError,
    Expect,
    FaultReset,
    Holds,
    Inject,
    JobCall,
    JobIs,
    JobSpec,
    Kill,
    LedgerHas,
    MesCall,
    NoCommand,
    OpcuaEventSeen,
    Problem,
    ResetAlarm,
    RobotIs,
    SafetyIs,
    Setup,
    Step,
    Stop,
    Wait,
)
from drills._parse import load_drill, load_drills

HEAD = 'name = "a drill"\ndescription = "what it shows"\n'


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return path


def problems(folder: Path, text: str, name: str = "drill.toml") -> list[tuple[int | None, str]]:
    """The (line, key) of each problem of one file; the file must be refused."""
    path = write(folder, name, text)
    with pytest.raises(DrillFileError) as refused:
        load_drill(path)
    assert all(problem.file == str(path) for problem in refused.value.problems)
    return [(problem.line, problem.key) for problem in refused.value.problems]


def only_problem(folder: Path, text: str) -> Problem:
    path = write(folder, "drill.toml", text)
    with pytest.raises(DrillFileError) as refused:
        load_drill(path)
    assert len(refused.value.problems) == 1, refused.value.problems
    return refused.value.problems[0]


GOOD = """
# A drill with every action and expectation.
name = "everything"
description = \"\"\"
Two lines of
description.\"\"\"

[setup]
requester = "op2"
approver = "sup1"
job = { id = "J1", program = 2, runs = 3 }

[[steps]]
text = "press the e-stop"
inject = "estop"
args = { circuit = 2 }

[[steps]]
expect.safety = { ok = false, reasons = ["estop", "safety_reset_required"] }
within_ms = 500

[[steps]]
[steps.expect.alarm]
key = "safety.estop"
state = "unack_active"
latched = true
first_out = true

[[steps]]
expect.job = { id = "J1", state = "Interrupted", substate = "Suspended" }

[[steps]]
expect.no_command = true
for_ms = 2000

[[steps]]
clear = "all"

[[steps]]
inject = "latency"
args = { latency_ms = 300 }

[[steps]]
inject = "light-curtain"

[[steps]]
wait_ms = 0

[[steps]]
job = { id = "J2", start = false, priority = 5 }

[[steps]]
job_call = { id = "J2", call = "start", as = "op1" }

[[steps]]
approve = "op2"

[[steps]]
expect.approval = { state = "executed" }

[[steps]]
stop = "viewer"

[[steps]]
fault_reset = "op1"

[[steps]]
reset_alarm = { key = "safety.estop" }

[[steps]]
kill = "gateways.plc"

[[steps]]
mes = { call = "StoreAndStart", job = { id = "M1", program = 3 } }

[[steps]]
mes = { call = "Disconnect" }

[[steps]]
expect.opcua_event = { job = "M1", state = "Running" }

[[steps]]
expect.robot = { mode = "safety-stop" }

[[steps]]
expect.ledger = { action = "job.", outcome = "refused" }

[[steps]]
expect.console = { banner = "NOT OK" }
within_ms = 1
"""


def test_a_good_file_parses_into_the_exact_model_values(tmp_path: Path) -> None:
    path = write(tmp_path, "everything.toml", GOOD)
    within = Holds.WITHIN
    expected: list[tuple[int, Action | Expect, str]] = [
        (6, Inject("estop", {"circuit": 2}), "press the e-stop"),
        (11, Expect(SafetyIs(False, ("estop", "safety_reset_required")), within, 500), ""),
        (15, Expect(AlarmIs("safety.estop", None, "unack_active", True, True), within, 1000), ""),
        (22, Expect(JobIs("J1", "Interrupted", "Suspended")), ""),
        (25, Expect(NoCommand(), Holds.THROUGHOUT, 2000), ""),
        (29, Clear("all"), ""),
        (32, Inject("latency", {"latency_ms": 300}), ""),
        (36, Inject("light-curtain", {}), ""),
        (39, Wait(0), ""),
        (42, CreateJob(JobSpec("J2", start=False, priority=5)), ""),
        (45, JobCall("J2", "start", "op1"), ""),
        (48, Approve("op2"), ""),
        (51, Expect(ApprovalIs(state="executed")), ""),
        (54, Stop("viewer"), ""),
        (57, FaultReset("op1"), ""),
        (60, ResetAlarm("safety.estop", "sup1"), ""),
        (63, Kill("gateways.plc"), ""),
        (66, MesCall("StoreAndStart", JobSpec("M1", program=3)), ""),
        (69, MesCall("Disconnect"), ""),
        (72, Expect(OpcuaEventSeen("M1", "Running")), ""),
        (75, Expect(RobotIs("safety-stop")), ""),
        (78, Expect(LedgerHas("job.", "refused")), ""),
        (81, Expect(ConsoleShows("NOT OK"), within, 1), ""),
    ]
    # The file's own lines, shifted by the leading newline that `write` strips.
    steps = tuple(
        Step(index, line + 6, does, text)
        for index, (line, does, text) in enumerate(expected, start=1)
    )
    assert load_drill(path) == Drill(
        name="everything",
        description="Two lines of\ndescription.",
        file=str(path),
        steps=steps,
        setup=Setup("op2", "sup1", JobSpec("J1", program=2, runs=3)),
    )
    assert [
        line for line, text in enumerate(path.read_text().splitlines(), 1) if text == "[[steps]]"
    ] == [step.line for step in steps]


def test_fault_arguments_come_back_as_the_mock_parses_them(tmp_path: Path) -> None:
    drill = load_drill(
        write(
            tmp_path,
            "d.toml",
            HEAD + '[[steps]]\ninject = "corrupt-image"\nargs = { variant = "INVALID" }\n'
            '[[steps]]\ninject = "exception-storm"\nargs = { rate = 1 }\n',
        )
    )
    assert [step.does for step in drill.steps] == [
        Inject("corrupt-image", {"variant": "invalid"}),
        Inject("exception-storm", {"rate": 1.0, "seed": 1}),
    ]


def test_a_section_and_an_inline_table_are_the_same_expectation(tmp_path: Path) -> None:
    inline = write(tmp_path, "a.toml", HEAD + '[[steps]]\nexpect.robot = { mode = "idle" }\n')
    section = write(tmp_path, "b.toml", HEAD + '[[steps]]\n[steps.expect.robot]\nmode = "idle"\n')
    assert load_drill(inline).steps[0].does == load_drill(section).steps[0].does


def test_an_unknown_step_key_is_refused_at_its_line(tmp_path: Path) -> None:
    problem = only_problem(
        tmp_path, HEAD + '\n[[steps]]\nwait_ms = 5\n\n[[steps]]\ninjekt = "estop"\n'
    )
    assert (problem.line, problem.key) == (8, "steps[2].injekt")
    assert "unknown step key 'injekt' (did you mean 'inject'?)" in problem.message


def test_an_unknown_key_inside_expect_alarm_names_the_allowed_keys(tmp_path: Path) -> None:
    problem = only_problem(
        tmp_path,
        HEAD + '[[steps]]\nwait_ms = 1\n[[steps]]\nexpect.alarm = {key = "x", colour = "red"}\n',
    )
    assert str(problem) == (
        f"{tmp_path / 'drill.toml'}:6: steps[2].expect.alarm.colour: "
        "unknown key 'colour'; allowed: key, active, state, latched, first_out"
    )


def test_an_unknown_key_in_a_section_is_found_on_its_own_line(tmp_path: Path) -> None:
    text = HEAD + '[[steps]]\n[steps.expect.alarm]\nkey = "x"\n# the colour\n\ncolour = "red"\n'
    assert problems(tmp_path, text) == [(8, "steps[1].expect.alarm.colour")]


def test_an_unknown_fault_kind_lists_the_known_kinds(tmp_path: Path) -> None:
    problem = only_problem(tmp_path, HEAD + '[[steps]]\ninject = "e-stop"\n')
    assert (problem.line, problem.key) == (4, "steps[1].inject")
    assert problem.message.startswith("unknown fault kind 'e-stop'; allowed: estop, guard-open,")
    assert "local-start" in problem.message and "did you mean 'estop'" in problem.message


@pytest.mark.parametrize(
    ("args", "line", "key", "message"),
    [
        (
            "args = { circuit = 7 }",
            5,
            "steps[1].args.circuit",
            "estop: circuit must be in 0..2, got 7",
        ),
        (
            "args = { circuit = true }",
            5,
            "steps[1].args.circuit",
            "estop: circuit must be an integer",
        ),
        (
            "args = { door = 1 }",
            5,
            "steps[1].args.door",
            "estop: unknown argument 'door' (takes circuit)",
        ),
        ("args = 3", 5, "steps[1].args", "must be a table, got 3"),
    ],
)
def test_bad_fault_arguments_are_refused_with_the_mocks_message(
    tmp_path: Path, args: str, line: int, key: str, message: str
) -> None:
    problem = only_problem(tmp_path, HEAD + f'[[steps]]\ninject = "estop"\n{args}\n')
    assert (problem.line, problem.key) == (line, key)
    assert problem.message.startswith(message)


def test_a_missing_required_fault_argument_points_at_the_inject(tmp_path: Path) -> None:
    problem = only_problem(tmp_path, HEAD + '[[steps]]\ntext = "slow"\ninject = "latency"\n')
    assert (problem.line, problem.key) == (5, "steps[1].inject")
    assert problem.message == "latency: missing argument latency_ms (usage: latency LATENCY_MS)"


def test_a_negative_within_ms_is_refused(tmp_path: Path) -> None:
    problem = only_problem(
        tmp_path, HEAD + "[[steps]]\nexpect.safety = { ok = true }\nwithin_ms = -5\n"
    )
    assert (problem.line, problem.key) == (5, "steps[1].within_ms")
    assert problem.message == "must be a positive integer (milliseconds), got -5"


def test_within_ms_and_for_ms_together_are_refused(tmp_path: Path) -> None:
    text = HEAD + "[[steps]]\nwithin_ms = 100\nexpect.no_command = true\nfor_ms = 100\n"
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (6, "steps[1].for_ms")
    assert "not both" in problem.message


def test_for_ms_on_an_action_is_refused(tmp_path: Path) -> None:
    problem = only_problem(tmp_path, HEAD + '[[steps]]\nclear = "estop"\nfor_ms = 100\n')
    assert (problem.line, problem.key) == (5, "steps[1].for_ms")
    assert "times an expectation; this step has none" in problem.message


def test_two_actions_in_one_step_are_refused(tmp_path: Path) -> None:
    problem = only_problem(tmp_path, HEAD + '[[steps]]\napprove = "op2"\n\nstop = "op1"\n')
    assert (problem.line, problem.key) == (6, "steps[1].stop")
    assert "one action per step: this step already has 'approve'" in problem.message


def test_an_action_and_an_expectation_in_one_step_are_refused(tmp_path: Path) -> None:
    text = HEAD + '[[steps]]\nkill = "web"\nexpect.robot = { mode = "idle" }\n'
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (5, "steps[1].expect")
    assert "an action or an expectation, not both" in problem.message


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        (HEAD + "[[steps]]\nwait_ms = \n", 4, "Invalid value"),
        (HEAD + "[[steps]]\nexpect.safety = { ok = false\n[[steps]]\n", 4, "column"),
        (HEAD + "[[steps]]\nwait_ms = 1\nwait_ms = 2\n", 5, "Cannot overwrite a value"),
        (HEAD + '[[steps]]\ntext = "unterminated\n', 4, "Illegal character"),
        (HEAD + "steps = [\n", 3, "at the end of the file"),
    ],
)
def test_a_toml_syntax_error_names_the_line_tomllib_names(
    tmp_path: Path, text: str, line: int, fragment: str
) -> None:
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (line, "")
    assert problem.message.startswith("TOML syntax error: ")
    assert fragment in problem.message


@pytest.mark.parametrize(
    ("text", "line", "key", "message"),
    [
        (
            '[setup]\njob = { id = "J1", runs = "5" }\n[[steps]]\nwait_ms = 1\n',
            4,
            "setup.job.runs",
            'must be an integer, got "5"',
        ),
        (
            "[[steps]]\nexpect.safety = {ok = true}\nwithin_ms = true\n",
            5,
            "steps[1].within_ms",
            "must be an integer (milliseconds), got true",
        ),
        ("[[steps]]\nwait_ms = 1.5\n", 4, "steps[1].wait_ms", "must be an integer (milliseconds)"),
        ("[[steps]]\nwait_ms = -1\n", 4, "steps[1].wait_ms", "must be at least 0 (milliseconds)"),
        (
            '[[steps]]\nexpect.safety = { ok = "no" }\n',
            4,
            "steps[1].expect.safety.ok",
            'must be true or false, got "no"',
        ),
        (
            '[[steps]]\nexpect.safety = { reasons = "estop" }\n',
            4,
            "steps[1].expect.safety.reasons",
            "must be an array of strings",
        ),
        (
            '[[steps]]\nexpect.safety = { reasons = ["estop", "e_stop"] }\n',
            4,
            "steps[1].expect.safety.reasons[2]",
            '"e_stop" is not allowed; allowed: link_down,',
        ),
        (
            "[setup]\nfresh_cell = 1\n[[steps]]\nwait_ms = 1\n",
            4,
            "setup.fresh_cell",
            "must be true or false, got 1",
        ),
        ("[[steps]]\nexpect.no_command = false\n", 4, "steps[1].expect.no_command", "must be true"),
        (
            '[[steps]]\nexpect.robot = { mode = "estop" }\n',
            4,
            "steps[1].expect.robot.mode",
            '"estop" is not allowed; allowed: disconnected, power-off,',
        ),
        (
            '[[steps]]\nkill = "plc"\n',
            4,
            "steps[1].kill",
            '"plc" is not allowed; allowed: cell.audit',
        ),
        ('[[steps]]\nmes = { call = "Start" }\n', 4, "steps[1].mes", "Start needs job"),
        (
            '[[steps]]\nmes = { call = "StoreAndStart", job = { id = "M1" } }\n'
            '[[steps]]\nmes = { call = "Connect", job = { id = "M1" } }\n',
            6,
            "steps[2].mes.job",
            "Connect moves the OPC UA link; it takes no job",
        ),
        (
            '[[steps]]\nclear = "safety-reset"\n',
            4,
            "steps[1].clear",
            "safety-reset is a momentary button press; there is nothing to clear",
        ),
        (
            '[[steps]]\nclear = "everything"\n',
            4,
            "steps[1].clear",
            "unknown fault kind 'everything'",
        ),
        ("[[steps]]\nexpect.safety = {}\n", 4, "steps[1].expect.safety", "says nothing to check"),
        (
            '[[steps]]\nexpect = { safety = { ok = true }, robot = { mode = "idle" } }\n',
            4,
            "steps[1].expect.robot",
            "one expectation per step",
        ),
        ('[[steps]]\nexpect.colour = "red"\n', 4, "steps[1].expect.colour", "unknown expectation"),
        (
            "[[steps]]\nexpect.alarm = { latched = true }\n",
            4,
            "steps[1].expect.alarm",
            "missing key 'key' (alarm key)",
        ),
        ("[[steps]]\ntext = 3\nwait_ms = 1\n", 4, "steps[1].text", "must be a string, got 3"),
        ('[[steps]]\ntext = "nothing"\n', 3, "steps[1]", "a step needs one action"),
        (
            "[[steps]]\nwait_ms = 1\nargs = { circuit = 1 }\n",
            5,
            "steps[1].args",
            "args belongs to inject",
        ),
        ('[[steps]]\napprove = ""\n', 4, "steps[1].approve", "must not be empty"),
        (
            '[setup]\napprover = "op1"\njob = { id = "J1" }\n[[steps]]\nwait_ms = 1\n',
            4,
            "setup.approver",
            "the approver must be another person than the requester",
        ),
        ("colour = 1\n[[steps]]\nwait_ms = 1\n", 3, "colour", "unknown key 'colour'"),
        ("steps = 3\n", 3, "steps", "must be one or more [[steps]] tables"),
    ],
)
def test_a_bad_value_is_refused_at_its_key(
    tmp_path: Path, text: str, line: int, key: str, message: str
) -> None:
    problem = only_problem(tmp_path, HEAD + text)
    assert (problem.line, problem.key) == (line, key)
    assert message in problem.message


def test_an_unknown_user_is_refused_with_the_sims_accounts(tmp_path: Path) -> None:
    text = HEAD + '[[steps]]\nreset_alarm = { key = "safety.estop", as = "op3" }\n'
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (4, "steps[1].reset_alarm.as")
    assert problem.message.startswith(
        '"op3" is not allowed; allowed: op1, op2, sup1, admin, viewer, mes'
    )


def test_a_job_id_never_created_is_refused(tmp_path: Path) -> None:
    text = HEAD + (
        '[setup]\njob = { id = "J1" }\n'
        '[[steps]]\nexpect.job = { id = "J2", state = "Running" }\n'
        '[[steps]]\njob = { id = "J2" }\n'
        '[[steps]]\njob_call = { id = "J3", call = "pause" }\n'
        '[[steps]]\nexpect.opcua_event = { job = "J2", state = "Running" }\n'
    )
    assert problems(tmp_path, text) == [(6, "steps[1].expect.job.id"), (10, "steps[3].job_call.id")]
    problem = only_problem(tmp_path, HEAD + '[[steps]]\njob_call = { id = "J9", call = "start" }\n')
    assert "unknown job 'J9': no step before this one creates it (none is created before it)" in (
        problem.message
    )


def test_a_job_created_twice_is_refused(tmp_path: Path) -> None:
    text = HEAD + '[setup]\njob = { id = "J1" }\n[[steps]]\njob = { id = "J1" }\n'
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (6, "steps[1].job.id")
    assert "already created ([setup] job)" in problem.message


def test_a_missing_name_is_refused_at_the_first_line(tmp_path: Path) -> None:
    problem = only_problem(tmp_path, '# no name\ndescription = "d"\n[[steps]]\nwait_ms = 1\n')
    assert (problem.line, problem.key) == (1, "name")
    assert problem.message.startswith('missing: a drill needs name = "..."')


def test_a_file_with_no_steps_is_refused(tmp_path: Path) -> None:
    assert problems(tmp_path, 'name = "n"\n\n') == [(1, "description"), (1, "steps")]


def test_every_problem_of_a_file_is_listed_in_line_order(tmp_path: Path) -> None:
    text = HEAD + (
        '[[steps]]\ninject = "estop"\nargs = { circuit = 9 }\n'
        "[[steps]]\nwait_ms = 10\nwithin_ms = 5\n"
        '[[steps]]\nexpect.alarm = { key = "k", colour = 1 }\nwithin_ms = 0\n'
        '[[steps]]\napprove = "nobody"\n'
    )
    assert problems(tmp_path, text) == [
        (5, "steps[1].args.circuit"),
        (8, "steps[2].within_ms"),
        (10, "steps[3].expect.alarm.colour"),
        (11, "steps[3].within_ms"),
        (13, "steps[4].approve"),
    ]


def test_lines_stay_right_after_comments_and_multiline_strings(tmp_path: Path) -> None:
    text = (
        'name = "n"\ndescription = """\n[[steps]]\nwait_ms = "not a key"\n"""\n'
        "# [[steps]]\n# colour = 1\n\n[[steps]]  # the first\nwait_ms = 1\n"
        '[[steps]]\n  "colour" = 1\n'
    )
    assert problems(tmp_path, text) == [(12, "steps[2].colour")]


def test_the_problems_of_several_files_are_reported_together(tmp_path: Path) -> None:
    good = write(tmp_path, "a.toml", HEAD + "[[steps]]\nwait_ms = 1\n")
    syntax = write(tmp_path, "b.toml", HEAD + "[[steps]\n")
    bad = write(tmp_path, "c.toml", 'name = "c"\ndescription = "d"\n[[steps]]\nkill = "db"\n')
    same = write(tmp_path, "d.toml", "# the same name again\n" + HEAD + "[[steps]]\nwait_ms = 2\n")
    with pytest.raises(DrillFileError) as refused:
        load_drills([good, syntax, bad, same, tmp_path / "missing.toml"])
    assert [(p.file, p.line, p.key) for p in refused.value.problems] == [
        (str(syntax), 3, ""),
        (str(bad), 4, "steps[1].kill"),
        (str(same), 2, "name"),
        (str(tmp_path / "missing.toml"), None, ""),
    ]
    duplicate = refused.value.problems[2].message
    assert (
        duplicate
        == f"drill name 'a drill' is already used by {good}:1; each drill needs its own name"
    )
    assert str(refused.value).count("\n") == 3


def test_a_folder_means_its_toml_files_in_name_order(tmp_path: Path) -> None:
    for name in ("b.toml", "a.toml", "c.txt"):
        write(tmp_path, name, f'name = "{name}"\ndescription = "d"\n[[steps]]\nwait_ms = 1\n')
    drills = load_drills([tmp_path, tmp_path / "a.toml"])
    assert [drill.name for drill in drills] == ["a.toml", "b.toml"]


def test_an_empty_selection_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DrillFileError) as refused:
        load_drills([])
    assert [str(p) for p in refused.value.problems] == ["drills: no drill file or folder given"]
    with pytest.raises(DrillFileError) as refused:
        load_drills([tmp_path])
    assert [str(p) for p in refused.value.problems] == [
        f"{tmp_path}: no drill files (*.toml) in it"
    ]


def test_the_library_is_the_packages_folder_and_every_file_in_it_loads() -> None:
    import drills

    assert library_dir() == Path(drills.__file__).resolve().parent / "library"
    shipped = sorted(library_dir().glob("*.toml"))
    assert [Path(drill.file) for drill in library()] == shipped


def test_the_example_in_the_docs_is_a_good_drill(tmp_path: Path) -> None:
    docs = Path(__file__).resolve().parents[2] / "docs" / "drills.md"
    example = docs.read_text().split("```toml\n", 1)[1].split("```", 1)[0]
    drill = load_drill(write(tmp_path, "estop.toml", example))
    assert drill.name == "estop-mid-cycle"
    assert drill.setup.job == JobSpec("J1", program=1, runs=50)
    assert drill.steps[0].does == Inject("estop", {"circuit": 0})


def test_a_step_key_under_an_expect_header_is_explained(tmp_path: Path) -> None:
    text = HEAD + '[[steps]]\n[steps.expect.alarm]\nkey = "k"\nwithin_ms = 10\n'
    problem = only_problem(tmp_path, text)
    assert (problem.line, problem.key) == (6, "steps[1].expect.alarm.within_ms")
    assert "within_ms belongs to the step itself: write it above the [steps.expect.alarm]" in (
        problem.message
    )
