"""docs/mockplc.md carries the tables generated from the code, so it cannot drift."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from mockplc import (
    REGISTER_MAP,
    render_drive_table,
    render_fault_table,
    render_object_table,
    render_opcua_table,
    render_program_table,
    render_reference,
    render_register_table,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "mockplc.md"


@pytest.mark.parametrize(
    "render",
    [
        render_register_table,
        render_opcua_table,
        render_program_table,
        render_fault_table,
        render_drive_table,
        render_object_table,
    ],
)
def test_doc_contains_the_generated_table(render: Callable[[], str]) -> None:
    assert render() in DOC.read_text(), (
        f"docs/mockplc.md is out of date: paste the output of `python -m mockplc docs` "
        f"({render.__name__})"
    )


def test_register_table_lists_every_point_once() -> None:
    table = render_register_table()
    for point in REGISTER_MAP:
        assert table.count(f"| {point.name} |") == 1
    assert "| 4-5 | PLC_UPTIME_S | read | u32 |" in table
    assert "| 103 | CMD_SEQ | read/write | u16 |" in table


def test_reference_has_every_section() -> None:
    reference = render_reference()
    for section in (
        "## Register map",
        "## OPC UA address space",
        "## Programs",
        "## Fault kinds",
        "## CANopen drives",
        "## Drive object dictionary",
    ):
        assert section in reference
