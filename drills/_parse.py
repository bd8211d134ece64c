"""Drill files (TOML) loaded into typed drills, or refused with every problem, file and line.

Strict by design: an unknown key, a value of the wrong type or out of range, an unknown fault
kind, user, service or job id is refused before any drill runs, so a typo never becomes a drill
that passes for the wrong reason. The checks come from the model's field declarations
(`_model.py`) through the key table (`_keys.py`), applied by `_filecheck.py`.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path

from drills._filecheck import FileCheck
from drills._model import Drill, DrillFileError, Problem
from drills._tomllines import syntax_error_line


def _check_file(path: Path) -> tuple[Drill | None, list[Problem], int]:
    """A file's drill (None if refused), its problems, and the line of its `name`."""
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [Problem(file, None, "", "no such file")], 1
    except (OSError, UnicodeDecodeError) as err:
        return None, [Problem(file, None, "", f"cannot read it: {err}")], 1
    check = FileCheck(file, text)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        line, message = syntax_error_line(str(err), check.lines.count)
        return None, [Problem(file, line, "", f"TOML syntax error: {message}")], 1
    drill = check.drill(doc)
    problems = sorted(check.problems, key=lambda p: p.line or 0)
    return (None if problems else drill), problems, check.lines.line_of(("name",))


def load_drill(path: Path) -> Drill:
    """One drill file, checked; DrillFileError with every problem if it cannot run."""
    if path.is_dir():
        raise DrillFileError([Problem(str(path), None, "", "a folder, not a drill file")])
    return load_drills([path])[0]


def _selected(paths: Sequence[Path], problems: list[Problem]) -> list[Path]:
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            found = sorted(path.glob("*.toml"))
            if not found:
                problems.append(Problem(str(path), None, "", "no drill files (*.toml) in it"))
            files.extend(found)
        else:
            files.append(path)
    # A file named twice (itself and through its folder) is one drill, run once.
    unique: dict[Path, Path] = {}
    for file in files:
        unique.setdefault(file.resolve(), file)
    return list(unique.values())


def load_drills(paths: Sequence[Path]) -> list[Drill]:
    """Drill files and folders of them (`*.toml`, sorted), checked together; DrillFileError
    with the problems of all of them if any cannot run, or if none is selected."""
    problems: list[Problem] = []
    files = _selected(paths, problems)
    if not files and not problems:
        problems.append(Problem("drills", None, "", "no drill file or folder given"))
    drills: list[Drill] = []
    names: dict[str, str] = {}
    for file in files:
        drill, found, name_line = _check_file(file)
        problems.extend(found)
        if drill is None:
            continue
        if drill.name in names:
            problems.append(
                Problem(
                    drill.file,
                    name_line,
                    "name",
                    f"drill name {drill.name!r} is already used by {names[drill.name]}; "
                    "each drill needs its own name",
                )
            )
            continue
        names[drill.name] = f"{drill.file}:{name_line}"
        drills.append(drill)
    if problems:
        raise DrillFileError(problems)
    return drills
