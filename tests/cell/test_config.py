"""The cell's programs in the config file: both forms read, every mistake refused naming its key,
the settings handed to the services intact, and the sim's programs those of the mock PLC."""

from __future__ import annotations

from pathlib import Path

import pytest

from cell import ConfigError, ProgramSpec, Settings, load_settings
from mockplc import PROGRAMS as MOCK_PROGRAMS

ROOT = Path(__file__).resolve().parents[2]


def _load(tmp_path: Path, text: str) -> Settings:
    config = tmp_path / "cell.toml"
    config.write_text(text)
    return load_settings(config, {})


def test_programs_are_read_with_names_cycle_times_and_the_default(tmp_path: Path) -> None:
    settings = _load(
        tmp_path,
        """
[programs]
default_cycle_s = 45

[programs.7]
name = "  spot-weld  "

[programs.1]
name = "pick-and-place"
cycle_s = 1.0
stop_at_cycle_end = true

[programs.65535]
name = "x"
cycle_s = 86400
""",
    )
    assert settings.programs == (
        ProgramSpec(1, "pick-and-place", 1.0, stop_at_cycle_end=True),
        ProgramSpec(7, "spot-weld", 45.0),
        ProgramSpec(65535, "x", 86400.0),
    )


def test_a_program_without_a_name_or_a_default_cycle_gets_both_defaults(tmp_path: Path) -> None:
    settings = _load(tmp_path, "[programs.3]\n")
    assert settings.programs == (ProgramSpec(3, "Program 3", 60.0),)


def test_the_old_list_form_still_reads_as_numbered_programs(tmp_path: Path) -> None:
    settings = _load(tmp_path, "programs = [3, 1]\n")
    assert settings.programs == (
        ProgramSpec(1, "Program 1", 60.0),
        ProgramSpec(3, "Program 3", 60.0),
    )


def test_the_programs_reach_a_service_process_intact() -> None:
    programs = (
        ProgramSpec(2, "palletize", 2.0),
        ProgramSpec(9, "long seam", 1800.5, stop_at_cycle_end=True),
    )
    settings = Settings(sim=True, programs=programs)
    again = Settings.from_json(settings.to_json())
    assert again == settings
    assert again.programs == programs


def test_the_sim_cell_has_the_mock_plcs_programs() -> None:
    # The supervisor may not import the mock, so its defaults are a copy: they must agree.
    assert [(p.number, p.name, p.cycle_s) for p in Settings().programs] == [
        (p.number, p.name, p.cycle_time_ms / 1000) for p in MOCK_PROGRAMS
    ]
    long_weld = Settings().programs[-1]
    assert (long_weld.number, long_weld.name, long_weld.cycle_s) == (6, "long-weld", 30.0)


def test_the_example_config_reads_as_it_says() -> None:
    settings = load_settings(ROOT / "deploy" / "cell.example.toml", {})
    assert settings.programs[0] == ProgramSpec(1, "pick-and-place", 1.0, stop_at_cycle_end=True)
    assert [p.name for p in settings.programs] == ["pick-and-place", "palletize", "machine-tend"]
    assert settings.programs[2].cycle_s == 60.0  # its default_cycle_s


REFUSED = [
    pytest.param("programs = []\n", "programs: no program: the cell needs at least one", id="none"),
    pytest.param(
        "[programs]\ndefault_cycle_s = 30\n", "[programs]: no program", id="table without any"
    ),
    pytest.param("programs = [0]\n", "programs[0]: 0 is outside 1..65535", id="list 0"),
    pytest.param("programs = [1, 70000]\n", "programs[1]: 70000 is outside", id="list too big"),
    pytest.param('programs = ["1"]\n', "programs[0]: '1' is not a program number", id="text"),
    pytest.param("programs = [true]\n", "programs[0]: True is not a program number", id="bool"),
    pytest.param("programs = [2, 2]\n", "programs: program 2 is listed twice", id="list twice"),
    pytest.param("programs = 5\n", "programs: expected a [programs] table", id="neither form"),
    pytest.param("[programs.0]\n", "[programs.0]: program number 0 is outside 1..65535", id="0"),
    pytest.param("[programs.65536]\n", "[programs.65536]: program number 65536", id="too big"),
    pytest.param("[programs.01]\n", "[programs.01]: a program's table is named by its number"),
    pytest.param("[programs.weld]\n", "[programs.weld]: a program's table is named by its"),
    pytest.param(
        '[programs.1]\nname = ""\n',
        "[programs.1] name: '': a program's name is 1 to 64",
        id="empty",
    ),
    pytest.param('[programs.1]\nname = "   "\n', "[programs.1] name: '   '", id="blank"),
    pytest.param(f'[programs.1]\nname = "{"x" * 65}"\n', "[programs.1] name:", id="65 chars"),
    pytest.param('[programs.1]\nname = "pick\\tplace"\n', "printable characters", id="tab"),
    pytest.param("[programs.1]\nname = 5\n", "[programs.1] name: 5:", id="name number"),
    pytest.param(
        '[programs.1]\nname = "weld"\n[programs.2]\nname = "Weld"\n',
        "[programs.2] name 'Weld': program 1 has that name already",
        id="same name",
    ),
    pytest.param(
        '[programs.4]\nname = "Program 2"\n[programs.2]\n',
        "[programs.2] name 'Program 2': program 4 has that name already",
        id="default name taken",
    ),
    pytest.param("[programs.1]\ncycle_s = 0\n", "[programs.1] cycle_s: 0 s: a cycle time is"),
    pytest.param("[programs.1]\ncycle_s = -2.5\n", "[programs.1] cycle_s: -2.5 s:"),
    pytest.param("[programs.1]\ncycle_s = 86400.5\n", "[programs.1] cycle_s: 86400.5 s:"),
    pytest.param("[programs.1]\ncycle_s = nan\n", "[programs.1] cycle_s: nan s:"),
    pytest.param("[programs.1]\ncycle_s = inf\n", "[programs.1] cycle_s: inf s:"),
    pytest.param(
        '[programs.1]\ncycle_s = "30"\n', "[programs.1] cycle_s: expected a number of seconds"
    ),
    pytest.param("[programs.1]\ncycle_s = true\n", "[programs.1] cycle_s: expected a number"),
    pytest.param(
        "[programs]\ndefault_cycle_s = 0\n[programs.1]\n", "[programs] default_cycle_s: 0 s:"
    ),
    pytest.param(
        '[programs.1]\nstop_at_cycle_end = "yes"\n',
        "[programs.1] stop_at_cycle_end: expected true or false, got 'yes'",
    ),
    pytest.param(
        "[programs.1]\nspeed = 50\n",
        "unknown config key [programs.1] speed: a program has name, cycle_s, stop_at_cycle_end",
    ),
    pytest.param(
        "[programs]\ncycle_s = 5\n[programs.1]\n",
        "unknown config key [programs] cycle_s: [programs] holds default_cycle_s and one",
    ),
]


@pytest.mark.parametrize(("text", "complaint"), REFUSED)
def test_a_wrong_program_config_is_refused_naming_the_key(
    tmp_path: Path, text: str, complaint: str
) -> None:
    with pytest.raises(ConfigError) as refused:
        _load(tmp_path, text)
    assert complaint in str(refused.value)


def test_the_slow_jobs_service_hook_is_for_the_simulator_only(tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    config.write_text("[sim]\njobs_submit_delay_s = 1.5\n")
    assert load_settings(config, {"sim": True}).sim_jobs_submit_delay_s == 1.5
    with pytest.raises(ConfigError, match="simulator only"):
        load_settings(config, {})
    config.write_text("[sim]\njobs_submit_delay_s = 60\n")
    with pytest.raises(ConfigError, match=r"outside 0\.\.30"):
        load_settings(config, {"sim": True})
