"""The checks of one drill file: the model's field declarations applied to its TOML values.

Every problem is recorded with its dotted key and line, and none stops the others, so one pass
lists all that is wrong with a file. Fault kinds and their arguments are checked by the mock
PLC's own table and parser.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from drills._keys import (
    ACTIONS,
    ACTIONS_BY_KEY,
    CHOICES,
    EXPECTATIONS,
    EXPECTATIONS_BY_KEY,
    MES_LINK_CALLS,
    MES_STORE_CALLS,
    STEP_KEYS_BY_KEY,
    TOP_KEYS,
    PlainKey,
    StepKind,
    ValueForm,
    hints_of,
    is_mapping,
    is_required,
    key_of,
    without_none,
)
from drills._model import (
    DEFAULT_WITHIN_MS,
    Action,
    Clear,
    CreateJob,
    Drill,
    Expect,
    Holds,
    Inject,
    JobCall,
    JobIs,
    MesCall,
    OpcuaEventSeen,
    Problem,
    Setup,
    Step,
)
from drills._tomllines import KeyLines, KeyPath
from mockplc import FAULT_SPECS, FaultError, fault_spec, parse_fault_args

# A value that failed its check (its problem is already recorded).
_BAD: Any = object()


def _dotted(path: KeyPath) -> str:
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def _shown(value: object) -> str:
    """A value as it was written in TOML, for messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return f"a {type(value).__name__}"


def _unknown_step_key(key: str) -> str:
    close = difflib.get_close_matches(key, [*ACTIONS_BY_KEY, *STEP_KEYS_BY_KEY], n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return (
        f"unknown step key {key!r}{hint}; a step has one action ({', '.join(ACTIONS_BY_KEY)}) "
        f"or expect, and may have {', '.join(k for k in STEP_KEYS_BY_KEY if k != 'expect')}"
    )


def _misplaced(path: KeyPath, key: str) -> str:
    """A hint for a step key written under a `[steps.expect...]` header, where TOML puts it
    into that table rather than into the step."""
    if path[:1] != ("steps",) or len(path) < 3 or key not in STEP_KEYS_BY_KEY:
        return ""
    header = ".".join(str(part) for part in ("steps", *path[2:]))
    inline = f"expect.{path[3]}" if len(path) > 3 else "expect.KIND"
    return (
        f". {key} belongs to the step itself: write it above the [{header}] header, or "
        f"write the expectation inline ({inline} = {{...}})"
    )


def _one_of(allowed: Iterable[str], given: str) -> str:
    allowed = list(allowed)
    close = difflib.get_close_matches(given, allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"allowed: {', '.join(allowed)}{hint}"


class FileCheck:
    """The checks of one drill file; every problem is kept, none stops the others."""

    def __init__(self, file: str, text: str) -> None:
        self.file = file
        self.lines = KeyLines(text)
        self.problems: list[Problem] = []
        # Job ids created so far in the drill, and where.
        self._jobs: dict[str, str] = {}

    def problem(self, path: KeyPath, message: str) -> Any:
        """Record a problem at a key; returns the failed-value marker."""
        self.problems.append(Problem(self.file, self.lines.line_of(path), _dotted(path), message))
        return _BAD

    # ------------------------------------------------------------------- values

    def _integer(self, raw: object, path: KeyPath, minimum: Any, unit: str) -> Any:
        if isinstance(raw, bool) or not isinstance(raw, int):
            return self.problem(path, f"must be an integer{unit}, got {_shown(raw)}")
        if minimum is not None and raw < minimum:
            least = "a positive integer" if minimum == 1 else f"at least {minimum}"
            return self.problem(path, f"must be {least}{unit}, got {raw}")
        return raw

    def _string(self, raw: object, path: KeyPath, choices: tuple[str, ...] | None) -> Any:
        if not isinstance(raw, str):
            return self.problem(path, f"must be a string, got {_shown(raw)}")
        if not raw.strip():
            return self.problem(path, "must not be empty")
        if choices is not None and raw not in choices:
            return self.problem(path, f"{_shown(raw)} is not allowed; {_one_of(choices, raw)}")
        return raw

    def value(
        self, owner: type[Any], spec: dataclasses.Field[Any], raw: object, path: KeyPath
    ) -> Any:
        """One field's value checked against its declared type, bounds and allowed values."""
        hint = without_none(hints_of(owner)[spec.name])
        choices = CHOICES.get((owner, spec.name))
        if hint is bool:
            if not isinstance(raw, bool):
                return self.problem(path, f"must be true or false, got {_shown(raw)}")
            return raw
        if hint is int:
            unit = " (milliseconds)" if str(path[-1]).endswith("_ms") else ""
            return self._integer(raw, path, spec.metadata.get("minimum"), unit)
        if hint is str:
            return self._string(raw, path, choices)
        if typing.get_origin(hint) is tuple:
            if not isinstance(raw, list):
                return self.problem(path, f"must be an array of strings, got {_shown(raw)}")
            items = [self._string(item, (*path, n), choices) for n, item in enumerate(raw, 1)]
            return _BAD if any(item is _BAD for item in items) else tuple(items)
        if is_mapping(hint):
            if not isinstance(raw, dict):
                return self.problem(path, f"must be a table, got {_shown(raw)}")
            return dict(raw)
        if dataclasses.is_dataclass(hint):
            return self.table(typing.cast(type[Any], hint), raw, path)
        raise TypeError(f"no check for {hint!r} ({owner.__name__}.{spec.name})")

    def fields(
        self, cls: type[Any], given: Mapping[str, tuple[object, KeyPath]], path: KeyPath
    ) -> Any:
        """A model object from the given field values (field name → raw value, its key path)."""
        values: dict[str, Any] = {}
        ok = True
        for spec in dataclasses.fields(cls):
            if spec.name in given:
                raw, at = given[spec.name]
                values[spec.name] = self.value(cls, spec, raw, at)
                ok = ok and values[spec.name] is not _BAD
            elif is_required(spec):
                doc = spec.metadata.get("doc", "")
                self.problem(path, f"missing key {key_of(spec)!r} ({doc})")
                ok = False
        if not ok:
            return _BAD
        made = cls(**values)
        check = _CHECKS.get(cls)
        if check is None:
            return made
        return check(self, made, {name: at for name, (_, at) in given.items()}, path)

    def table(self, cls: type[Any], raw: object, path: KeyPath) -> Any:
        """A model object from a TOML table whose keys are the class's fields."""
        keys = {key_of(spec): spec for spec in dataclasses.fields(cls)}
        if not isinstance(raw, dict):
            return self.problem(path, f"must be a table {{{', '.join(keys)}}}, got {_shown(raw)}")
        ok = True
        for key in raw:
            if key not in keys:
                message = f"unknown key {key!r}; {_one_of(keys, key)}"
                self.problem((*path, key), message + _misplaced(path, key))
                ok = False
        given = {keys[k].name: (v, (*path, k)) for k, v in raw.items() if k in keys}
        made = self.fields(cls, given, path)
        return made if ok else _BAD

    # ------------------------------------------------------------------- steps

    def step_kind(self, kind: StepKind, step: Mapping[str, Any], path: KeyPath) -> Any:
        """An action or expectation from its key's value, as its form says."""
        at = (*path, kind.key)
        raw = step[kind.key]
        specs = dataclasses.fields(kind.cls)
        if kind.form is ValueForm.FLAG:
            if raw is not True:
                return self.problem(at, f"must be true (it has nothing to set), got {_shown(raw)}")
            return kind.cls()
        if kind.form is ValueForm.TABLE:
            return self.table(kind.cls, raw, at)
        given: dict[str, tuple[object, KeyPath]] = {specs[0].name: (raw, at)}
        if kind.sibling and kind.sibling in step:
            given[specs[1].name] = (step[kind.sibling], (*path, kind.sibling))
        return self.fields(kind.cls, given, at)

    def step(self, index: int, raw: object) -> Step | None:
        """One `[[steps]]` table: one action, or one expectation with its timing."""
        path: KeyPath = ("steps", index)
        line = self.lines.line_of(path)
        if not isinstance(raw, dict):
            self.problem(path, f"a step must be a table ([[steps]]), got {_shown(raw)}")
            return None
        before = len(self.problems)
        for key in raw:
            if key not in ACTIONS_BY_KEY and key not in STEP_KEYS_BY_KEY:
                self.problem((*path, key), _unknown_step_key(key))
        actions = [kind for kind in ACTIONS if kind.key in raw]
        expects = "expect" in raw
        timing = [key for key in ("within_ms", "for_ms") if key in raw]
        if len(self.problems) == before and not actions and not expects:
            self.problem(path, f"a step needs one action ({', '.join(ACTIONS_BY_KEY)}) or expect")
        for extra in actions[1:]:
            self.problem(
                (*path, extra.key),
                f"one action per step: this step already has {actions[0].key!r}; "
                "give each its own [[steps]]",
            )
        if actions and expects:
            self.problem(
                (*path, "expect"),
                f"a step is an action or an expectation, not both: this one has "
                f"{actions[0].key!r}; give the expect its own [[steps]]",
            )
        if "args" in raw and not any(kind.key == "inject" for kind in actions):
            self.problem((*path, "args"), "args belongs to inject; this step has no inject")
        if not expects:
            for key in timing:
                self.problem(
                    (*path, key),
                    f"{key} times an expectation; this step has none (to pause, give a "
                    "step of its own with wait_ms)",
                )
        elif len(timing) == 2:
            self.problem(
                (*path, "for_ms"),
                "give within_ms (holds at some look) or for_ms (holds at every look), not both",
            )
        text = raw.get("text", "")
        if not isinstance(text, str):
            self.problem((*path, "text"), f"must be a string, got {_shown(text)}")
        limits = {
            key: self._integer(
                raw[key], (*path, key), STEP_KEYS_BY_KEY[key].minimum, " (milliseconds)"
            )
            for key in timing
            if expects
        }
        does: Action | Expect | Any = _BAD
        if actions:
            does = self.step_kind(actions[0], raw, path)
        elif expects:
            does = self.expectation(raw["expect"], (*path, "expect"), limits)
        self._track_jobs(index, raw, does, path)
        if len(self.problems) > before or does is _BAD:
            return None
        return Step(index=index, line=line, does=does, text=str(text))

    def expectation(self, raw: object, path: KeyPath, limits: Mapping[str, Any]) -> Any:
        """The `expect` table: exactly one expectation key."""
        if not isinstance(raw, dict) or not raw:
            keys = ", ".join(EXPECTATIONS_BY_KEY)
            return self.problem(path, f"must be a table with one of {keys}, got {_shown(raw)}")
        for key in raw:
            if key not in EXPECTATIONS_BY_KEY:
                self.problem(
                    (*path, key),
                    f"unknown expectation {key!r}; {_one_of(EXPECTATIONS_BY_KEY, key)}"
                    + _misplaced(path, key),
                )
        kinds = [kind for kind in EXPECTATIONS if kind.key in raw]
        for extra in kinds[1:]:
            self.problem(
                (*path, extra.key),
                f"one expectation per step: this step already expects {kinds[0].key!r}; "
                "give each its own [[steps]]",
            )
        if len(kinds) != 1 or len(raw) != 1:
            return _BAD
        kind = kinds[0]
        specs = dataclasses.fields(kind.cls)
        if specs and raw[kind.key] == {} and not any(is_required(spec) for spec in specs):
            # Every field optional and none given: it would hold whatever the cell did.
            keys = ", ".join(key_of(spec) for spec in specs)
            return self.problem((*path, kind.key), f"says nothing to check; give one of {keys}")
        what = self.step_kind(kind, raw, path)
        if what is _BAD or any(limit is _BAD for limit in limits.values()):
            return _BAD
        if "for_ms" in limits:
            return Expect(what=what, holds=Holds.THROUGHOUT, limit_ms=limits["for_ms"])
        return Expect(what=what, limit_ms=limits.get("within_ms", DEFAULT_WITHIN_MS))

    # ------------------------------------------------------------------- job ids

    def created(self, job_id: str, where: str) -> None:
        """A job id a step or the setup creates, for the references after it."""
        self._jobs.setdefault(job_id, where)

    def _reference(self, job_id: str, path: KeyPath) -> None:
        if job_id in self._jobs:
            return
        if not self._jobs:
            known = "none is created before it"
        else:
            known = "created before it: " + ", ".join(
                f"{known_id!r} ({where})" for known_id, where in self._jobs.items()
            )
        self.problem(
            path,
            f"unknown job {job_id!r}: no step before this one creates it ({known}); a job "
            "comes from [setup] job, a job step or a mes Store/StoreAndStart",
        )

    def _track_jobs(self, index: int, raw: Mapping[str, Any], does: Any, path: KeyPath) -> None:
        where = f"step {index}"
        if isinstance(does, JobCall):
            self._reference(does.id, (*path, "job_call", "id"))
        elif isinstance(does, Expect) and isinstance(does.what, JobIs):
            self._reference(does.what.id, (*path, "expect", "job", "id"))
        elif isinstance(does, Expect) and isinstance(does.what, OpcuaEventSeen):
            self._reference(does.what.job, (*path, "expect", "opcua_event", "job"))
        elif isinstance(does, CreateJob):
            if does.job.id in self._jobs:
                self.problem(
                    (*path, "job", "id"),
                    f"job {does.job.id!r} is already created ({self._jobs[does.job.id]}); "
                    "give each job its own id",
                )
            self.created(does.job.id, where)
        elif isinstance(does, MesCall) and does.job is not None:
            if does.call in MES_STORE_CALLS:
                self.created(does.job.id, where)
        elif does is _BAD:
            # A step refused for another reason still names the job it would create, so the
            # steps after it are not refused for a reference to that job as well.
            for table in (raw.get("job"), (raw.get("mes") or {}).get("job")):
                if isinstance(table, dict) and isinstance(table.get("id"), str):
                    self.created(table["id"], where)

    # ------------------------------------------------------------------- the file

    def drill(self, doc: Mapping[str, Any]) -> Drill | None:
        """The whole file."""
        top = {key.key: key for key in TOP_KEYS}
        for key in doc:
            if key not in top:
                self.problem((key,), f"unknown key {key!r}; {_one_of(top, key)}")
        texts = {key: self._top_string(doc, top[key]) for key in ("name", "description")}
        setup: Any = Setup()
        if "setup" in doc:
            setup = self.table(Setup, doc["setup"], ("setup",))
        if isinstance(setup, Setup) and setup.job is not None:
            self.created(setup.job.id, "[setup] job")
        steps = self._steps(doc)
        if self.problems or setup is _BAD or steps is None:
            return None
        return Drill(
            name=texts["name"],
            description=texts["description"],
            file=self.file,
            steps=steps,
            setup=setup,
        )

    def _top_string(self, doc: Mapping[str, Any], key: PlainKey) -> str:
        if key.key not in doc:
            self.problem((key.key,), f'missing: a drill needs {key.key} = "..." ({key.doc})')
            return ""
        value = self._string(doc[key.key], (key.key,), None)
        return "" if value is _BAD else str(value)

    def _steps(self, doc: Mapping[str, Any]) -> tuple[Step, ...] | None:
        raw = doc.get("steps")
        if raw is None:
            self.problem(("steps",), "missing: a drill needs at least one [[steps]] table")
            return None
        if not isinstance(raw, list) or not raw:
            self.problem(("steps",), "must be one or more [[steps]] tables")
            return None
        steps = [self.step(index, item) for index, item in enumerate(raw, 1)]
        if any(step is None for step in steps):
            return None
        return tuple(step for step in steps if step is not None)


# --------------------------------------------------------------------------- per-class checks


def _check_inject(check: FileCheck, made: Inject, at: Mapping[str, KeyPath], path: KeyPath) -> Any:
    try:
        fault_spec(made.kind)
    except FaultError:
        known = [spec.kind.value for spec in FAULT_SPECS]
        return check.problem(
            at["kind"], f"unknown fault kind {made.kind!r}; {_one_of(known, made.kind)}"
        )
    try:
        _, parsed = parse_fault_args(made.kind, made.args)
    except FaultError as err:
        where = at.get("args", at["kind"])
        for name in made.args:
            if f"{made.kind}: {name} " in str(err) or repr(name) in str(err):
                where = (*where, name)
                break
        return check.problem(where, str(err))
    return Inject(kind=made.kind, args=parsed)


def _check_clear(check: FileCheck, made: Clear, at: Mapping[str, KeyPath], path: KeyPath) -> Any:
    if made.kind == "all":
        return made
    try:
        spec = fault_spec(made.kind)
    except FaultError:
        known = ["all", *(spec.kind.value for spec in FAULT_SPECS)]
        return check.problem(
            at["kind"], f"unknown fault kind {made.kind!r}; {_one_of(known, made.kind)}"
        )
    if spec.momentary:
        return check.problem(
            at["kind"], f"{made.kind} is a momentary button press; there is nothing to clear"
        )
    return made


def _check_mes(check: FileCheck, made: MesCall, at: Mapping[str, KeyPath], path: KeyPath) -> Any:
    if made.call in MES_LINK_CALLS and made.job is not None:
        return check.problem(at["job"], f"{made.call} moves the OPC UA link; it takes no job")
    if made.call not in MES_LINK_CALLS and made.job is None:
        return check.problem(
            path, f"{made.call} needs job = {{id = ...}}: the job order it concerns"
        )
    return made


def _check_setup(check: FileCheck, made: Setup, at: Mapping[str, KeyPath], path: KeyPath) -> Any:
    if made.job is not None and made.approver == made.requester:
        return check.problem(
            at.get("approver", path),
            f"the approver must be another person than the requester ({made.requester!r}): "
            "a job's start needs a second signature",
        )
    return made


_CHECKS: dict[type[Any], Callable[[FileCheck, Any, Mapping[str, KeyPath], KeyPath], Any]] = {
    Inject: _check_inject,
    Clear: _check_clear,
    MesCall: _check_mes,
    Setup: _check_setup,
}
