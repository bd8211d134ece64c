"""The drill-file reference, generated from the model's declarations and the mock's fault table.

docs/drills.md carries it between two markers; `splice_reference` keeps it current, and a test
fails when the docs and the code disagree.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from drills._keys import (
    ACTIONS,
    ALLOWED_NOTES,
    CHOICES,
    EXPECTATIONS,
    STEP_KEYS,
    TOP_KEYS,
    PlainKey,
    StepKind,
    ValueForm,
    hints_of,
    is_required,
    key_of,
    type_name,
)
from drills._model import JobSpec, Setup
from mockplc import FAULT_SPECS, FaultParam, FaultSpec

START_MARKER = "<!-- drill-reference:start -->"
END_MARKER = "<!-- drill-reference:end -->"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _toml(value: object) -> str:
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if value is None:
        return "—"
    if value == ():
        return "`[]`"
    if value == {}:
        return "`{}`"
    return f"`{value}`"


def _default(spec: dataclasses.Field[Any]) -> str:
    if is_required(spec):
        return "required"
    if spec.default_factory is not dataclasses.MISSING:
        return _toml(spec.default_factory())
    return _toml(spec.default)


def _allowed(cls: type[Any], spec: dataclasses.Field[Any]) -> str:
    parts: list[str] = []
    choices = CHOICES.get((cls, spec.name))
    if choices:
        parts.append(", ".join(f"`{choice}`" for choice in choices))
    minimum = spec.metadata.get("minimum")
    if minimum is not None:
        parts.append(f"≥ {minimum}")
    note = ALLOWED_NOTES.get((cls, spec.name))
    if note:
        parts.append(note)
    return "; ".join(parts)


_FIELD_HEADER = ["| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]


def _field_rows(cls: type[Any], keys: dict[str, str] | None = None) -> list[str]:
    """One row per field; `keys` renames fields whose key in the file is another (a scalar)."""
    rows = []
    for spec in dataclasses.fields(cls):
        key = (keys or {}).get(spec.name, key_of(spec))
        kind = type_name(hints_of(cls)[spec.name])
        rows.append(
            f"| `{key}` | {kind} | {_default(spec)} | {_cell(_allowed(cls, spec))} "
            f"| {_cell(str(spec.metadata.get('doc', '')))} |"
        )
    return rows


def _plain_rows(keys: tuple[PlainKey, ...]) -> list[str]:
    rows = []
    for key in keys:
        default = "required" if key.required else (f"`{key.default}`" if key.default else "—")
        bound = f"≥ {key.minimum}" if key.minimum is not None else ""
        rows.append(f"| `{key.key}` | {key.type_name} | {default} | {bound} | {_cell(key.doc)} |")
    return rows


def _kind_section(kind: StepKind, prefix: str) -> list[str]:
    title = f"{prefix}{kind.key}"
    doc = (kind.cls.__doc__ or "").strip()
    lines = [f"#### `{title}`\n", f"{doc}\n"]
    specs = dataclasses.fields(kind.cls)
    if kind.form is ValueForm.FLAG:
        lines.append(f"Written `{title} = true`; it has no keys.\n")
        return lines
    if kind.form is ValueForm.SCALAR:
        keys = {specs[0].name: kind.key}
        if kind.sibling:
            keys[specs[1].name] = kind.sibling
        value = "N" if type_name(hints_of(kind.cls)[specs[0].name]) == "integer" else '"..."'
        written = f"`{title} = {value}`" + (
            f", with `{kind.sibling} = {{...}}` beside it" if kind.sibling else ""
        )
        lines += [f"Written {written}.\n", *_FIELD_HEADER, *_field_rows(kind.cls, keys), ""]
        return lines
    if kind.form is ValueForm.WRAPPED:
        lines += [f"Written `{title} = {{id, ...}}`, a job order (see Job order).\n"]
        return lines
    table = ", ".join(key_of(spec) for spec in specs)
    lines += [f"Written `{title} = {{{table}}}`.\n", *_FIELD_HEADER, *_field_rows(kind.cls), ""]
    return lines


def _param(param: FaultParam) -> str:
    if param.choices:
        shown = "one of " + ", ".join(f"`{choice}`" for choice in param.choices)
    elif param.minimum is not None and param.maximum is not None:
        shown = f"{param.value_type.value} {param.minimum:g}..{param.maximum:g}"
    else:
        shown = param.value_type.value
    if param.default_doc:
        default = f"default: {param.default_doc}"
    elif param.default is not None:
        default = f"default {_toml(param.default)}"
    else:
        default = "required"
    return f"`{param.name}`: {param.doc}, {shown}, {default}"


def _fault_row(spec: FaultSpec) -> str:
    args = "<br>".join(_param(param) for param in spec.params) or "none"
    clear = "momentary, nothing to clear" if spec.momentary else f'`clear = "{spec.kind.value}"`'
    return (
        f"| `{spec.kind.value}` | {_cell(args)} | {_cell(spec.doc)} "
        f"| {_cell(spec.client_sees)} | {clear} |"
    )


def render_reference() -> str:
    """The drill-file reference in Markdown: every key, its type, default, bounds and meaning."""
    lines = [
        "<!-- Generated from drills/_model.py, drills/_keys.py and the mock PLC's fault table by "
        "`cell drill reference --write docs/drills.md`; edit those, not this. -->\n",
        "### Top-level keys\n",
        *_FIELD_HEADER,
        *_plain_rows(TOP_KEYS),
        "",
        "### `[setup]`\n",
        f"{(Setup.__doc__ or '').strip()}\n",
        *_FIELD_HEADER,
        *_field_rows(Setup),
        "",
        "### Job order (`[setup] job`, the `job` action, `mes.job`)\n",
        f"{(JobSpec.__doc__ or '').strip()}\n",
        *_FIELD_HEADER,
        *_field_rows(JobSpec),
        "",
        "### Step keys\n",
        "Each `[[steps]]` table has exactly one action key or one `expect`, and may have these:\n",
        *_FIELD_HEADER,
        *_plain_rows(STEP_KEYS),
        "",
        "### Actions\n",
    ]
    for kind in ACTIONS:
        lines += _kind_section(kind, "")
    lines += [
        "### Expectations\n",
        "One per step, under `expect`. A key left out of an expectation is not checked; "
        "an expectation whose keys are all optional needs at least one.\n",
    ]
    for kind in EXPECTATIONS:
        lines += _kind_section(kind, "expect.")
    lines += [
        "### Fault kinds\n",
        "What `inject` takes, from the mock PLC's own table; `args` are checked by the mock's "
        "own argument parser when the file is loaded.\n",
        "| kind | args | what it does | what the supervisor sees | clear |",
        "|---|---|---|---|---|",
        *(_fault_row(spec) for spec in FAULT_SPECS),
    ]
    return "\n".join(lines) + "\n"


def splice_reference(text: str) -> str:
    """`text` (docs/drills.md) with the part between the reference markers regenerated."""
    start = text.find(START_MARKER)
    end = text.find(END_MARKER)
    if start < 0 or end < start:
        raise ValueError(f"the text has no {START_MARKER} ... {END_MARKER} pair to replace")
    head = text[: start + len(START_MARKER)]
    return f"{head}\n\n{render_reference()}\n{text[end:]}"
