"""The NodeSets from `make setup`, the two in-memory fixes, and refusing to start without them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from cell import Settings
from gateways.mes import _service
from gateways.mes._nodesets import (
    DEFAULT_DIR,
    NODESET_FILES,
    NodeSetsMissing,
    patch,
    read_patched,
)
from tests.conftest import ROOT


def test_make_setup_put_the_five_nodesets_in_the_checkout() -> None:
    missing = [name for name in NODESET_FILES if not (DEFAULT_DIR / name).is_file()]
    assert not missing, f"run `make setup`: {missing} missing from {DEFAULT_DIR}"
    assert list(DEFAULT_DIR.glob(".stamp-*")), "the stamp names the pinned package version"


def test_the_fixes_drop_design_tool_nodes_and_integer_option_sets() -> None:
    patched = {p.name: p for p in read_patched(DEFAULT_DIR)}
    di = patched["Opc.Ua.Di.NodeSet2.xml"]
    assert (di.design_tool_only_dropped, di.option_sets_dropped) == (9, 2)
    jobs = patched["Opc.Ua.Machinery.Jobs.Nodeset2.xml"]
    assert (jobs.design_tool_only_dropped, jobs.option_sets_dropped) == (0, 1)
    for nodeset in patched.values():
        assert 'DesignToolOnly="true"' not in nodeset.xml
        assert 'IsOptionSet="true"' not in nodeset.xml
    # The OutputInfoType DataType itself stays, as a Byte alias with its bit names.
    assert 'BrowseName="1:OutputInfoType"' in jobs.xml


def test_patch_leaves_other_nodes_alone() -> None:
    xml = (
        '<UANodeSet><UAObject NodeId="ns=1;i=1" BrowseName="1:Keep"><DisplayName>K</DisplayName>'
        '</UAObject><UAObject NodeId="ns=1;i=2" BrowseName="1:Drop" DesignToolOnly="true">'
        "<DisplayName>D</DisplayName></UAObject>"
        '<UADataType NodeId="ns=1;i=3" BrowseName="1:Bits"><Definition Name="1:Bits" '
        'IsOptionSet="true"><Field Name="A" Value="0"/></Definition></UADataType></UANodeSet>'
    )
    patched = patch("x.xml", xml)
    assert (patched.design_tool_only_dropped, patched.option_sets_dropped) == (1, 1)
    assert "1:Keep" in patched.xml and "1:Drop" not in patched.xml
    assert '<UADataType NodeId="ns=1;i=3" BrowseName="1:Bits"></UADataType>' in patched.xml


def test_missing_nodesets_name_make_setup(tmp_path: Path) -> None:
    with pytest.raises(NodeSetsMissing, match="make setup"):
        read_patched(tmp_path)


async def test_the_service_refuses_to_start_without_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CELL_NODESETS_DIR", str(tmp_path))
    context = types.SimpleNamespace(settings=Settings(sim=True))
    with pytest.raises(NodeSetsMissing, match=r"run `make setup`"):
        async with _service.build(context):  # type: ignore[arg-type]
            pass


def test_the_service_process_says_what_to_run_in_one_line(tmp_path: Path) -> None:
    # What an integrator sees in the log when `make setup` was skipped: a line, no traceback.
    settings = tmp_path / "settings.json"
    settings.write_text(Settings(sim=True, state_dir=str(tmp_path / "state")).to_json())
    empty = tmp_path / "nodesets"
    empty.mkdir()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "gateways.mes",
            "--host-socket",
            str(tmp_path / "never.sock"),
            "--settings",
            str(settings),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={**os.environ, "CELL_NODESETS_DIR": str(empty)},
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    (line,) = [json.loads(text) for text in result.stderr.splitlines() if "cannot start" in text]
    assert line["level"] == "error" and "run `make setup`" in line["msg"]
