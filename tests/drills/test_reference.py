"""The drill-file reference in docs/drills.md is the one the code generates, and it covers every
key the parser accepts and every fault kind the mock PLC can inject."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from drills._keys import ACTIONS, EXPECTATIONS, STEP_KEYS, TOP_KEYS, ValueForm, key_of
from drills._model import JobSpec, Setup
from drills._reference import END_MARKER, START_MARKER, render_reference, splice_reference
from mockplc import FAULT_SPECS

DOCS = Path(__file__).resolve().parents[2] / "docs" / "drills.md"


def _section(reference: str, title: str) -> str:
    """The text under one `####` heading, up to the next heading."""
    rest = reference.split(f"#### `{title}`\n", 1)[1]
    return rest.split("\n#", 1)[0]


def test_the_docs_carry_exactly_the_generated_reference() -> None:
    text = DOCS.read_text(encoding="utf-8")
    between = text.split(START_MARKER, 1)[1].split(END_MARKER, 1)[0]
    assert between.strip() == render_reference().strip(), (
        "docs/drills.md is stale: run `cell drill reference --write docs/drills.md`"
    )
    assert splice_reference(text) == text


def test_every_action_and_expectation_key_is_documented_with_its_fields() -> None:
    reference = render_reference()
    for kind in ACTIONS:
        section = _section(reference, kind.key)
        assert (kind.cls.__doc__ or "").strip() in section
        if kind.form is ValueForm.SCALAR:
            assert f"| `{kind.key}` |" in section
        elif kind.form is ValueForm.TABLE:
            for spec in dataclasses.fields(kind.cls):
                assert f"| `{key_of(spec)}` |" in section, (kind.key, spec.name)
    for kind in EXPECTATIONS:
        section = _section(reference, f"expect.{kind.key}")
        for spec in dataclasses.fields(kind.cls):
            assert f"| `{key_of(spec)}` |" in section, (kind.key, spec.name)
    for key in (*TOP_KEYS, *STEP_KEYS):
        assert f"| `{key.key}` |" in reference
    for cls in (Setup, JobSpec):
        for spec in dataclasses.fields(cls):
            assert f"| `{key_of(spec)}` |" in reference


def test_every_fault_kind_of_the_mock_is_in_the_reference_with_its_arguments() -> None:
    reference = render_reference().split("### Fault kinds\n", 1)[1]
    rows = {
        line.split("|")[1].strip(): line
        for line in reference.splitlines()
        if line.startswith("| `")
    }
    assert sorted(rows) == sorted(f"`{spec.kind.value}`" for spec in FAULT_SPECS)
    for spec in FAULT_SPECS:
        row = rows[f"`{spec.kind.value}`"]
        assert spec.doc in row
        for param in spec.params:
            assert f"`{param.name}`: {param.doc}" in row
        assert ("momentary" in row) == spec.momentary


def test_splice_replaces_only_what_is_between_the_markers() -> None:
    text = f"# Title\n\nprose\n\n{START_MARKER}\nold reference\n{END_MARKER}\n\nafter\n"
    spliced = splice_reference(text)
    assert spliced.startswith(f"# Title\n\nprose\n\n{START_MARKER}\n")
    assert spliced.endswith(f"{END_MARKER}\n\nafter\n")
    assert "old reference" not in spliced and render_reference() in spliced
    assert splice_reference(spliced) == spliced


def test_splice_refuses_a_text_without_the_markers() -> None:
    with pytest.raises(ValueError, match="drill-reference:start"):
        splice_reference("# Drills\n\nno markers here\n")
