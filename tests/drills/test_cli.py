"""`python -m drills` as a person or the console's page runs it: malformed files refused before
any cell starts, a fresh cell of its own, `--cell URL` against a running cell (JSON progress,
exit 1 on a failed expectation), and a cell that is not simulated refused untouched."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cell_flow import journal_index, mock_of
from tests.conftest import ROOT, RunningCell

pytestmark = pytest.mark.timeout(240)

QUICK = """
name = "quick-estop"
description = "an e-stop on an idle cell, and the reset"

[[steps]]
inject = "estop"
args = { circuit = 1 }

[[steps]]
expect.safety = { ok = false, reasons = ["estop"] }

[[steps]]
clear = "estop"

[[steps]]
inject = "safety-reset"

[[steps]]
expect.safety = { ok = true }
within_ms = 3000
"""

CANNOT_HOLD = """
name = "ended-while-estop"
description = "expects the job Ended while the e-stop is pressed: it cannot be"

[setup]
job = { id = "J1", program = 1, runs = 50 }

[[steps]]
inject = "estop"

[[steps]]
expect.job = { id = "J1", state = "Ended" }
within_ms = 600

[[steps]]
expect.safety = { ok = false }
"""


def drills(*args: str, timeout_s: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "drills", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
        check=False,
    )


def fresh_cell_traces() -> set[str]:
    """What a fresh cell of the runner leaves while it lives: its folders and processes."""
    folders = {str(p) for p in Path("/tmp").glob("drill-cell-*")}
    processes = set()
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            words = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if any(w.startswith(b"/tmp/drill-cell-") for w in words):
            processes.add(cmdline.parent.name)
    return folders | processes


def test_malformed_files_exit_2_with_every_problem_and_start_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "bad"\ndescription = "two mistakes"\n\n[[steps]]\ninject = "e-stop"\n\n'
        "[[steps]]\nexpect.safety = { ok = false }\nwithin_ms = -5\n"
    )
    good = tmp_path / "good.toml"
    good.write_text(QUICK)
    report = tmp_path / "report"
    before = fresh_cell_traces()
    started = time.monotonic()
    done = drills("run", str(good), str(bad), "--report", str(report))
    assert done.returncode == 2, done
    problems = done.stderr.strip().splitlines()
    assert len(problems) == 2, done.stderr
    assert problems[0].startswith(f"{bad}:5: steps[1].inject: unknown fault kind 'e-stop'")
    assert problems[1].startswith(f"{bad}:9: steps[2].within_ms:")
    assert "Traceback" not in done.stderr and done.stdout == ""
    # Nothing was started: no cell folder, no cell process, no report, and no waiting for one.
    assert fresh_cell_traces() == before
    assert not report.exists()
    assert time.monotonic() - started < 15


def test_a_run_without_cell_starts_a_fresh_one_and_stops_it(tmp_path: Path) -> None:
    report = tmp_path / "report"
    before = fresh_cell_traces()
    started = time.monotonic()
    # A library drill by its name, as the console's drills page asks for one.
    done = drills("run", "light-curtain-mid-cycle", "--report", str(report), "--progress", "json")
    took_s = time.monotonic() - started
    assert done.returncode == 0, done.stdout + done.stderr
    events = [json.loads(line) for line in done.stdout.splitlines()]
    assert events[0]["event"] == "run-start" and events[0]["cell"]["fresh"] is True
    assert events[-1] == {"event": "run-end", "passed": True, "report": str(report)}
    assert "cell ready" in (report / "cell-run.log").read_text()
    saved = json.loads((report / "report.json").read_text())
    assert [d["outcome"] for d in saved["drills"]] == ["passed"]
    # The cell is gone with the run: its folders and processes.
    assert fresh_cell_traces() == before
    print(f"\nlight-curtain-mid-cycle on a fresh cell: {took_s:.1f} s with the cell's start")


def test_cell_url_runs_on_the_running_cell_with_json_progress(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    path = tmp_path / "quick.toml"
    path.write_text(QUICK)
    url, state = shared_cell.base_url, shared_cell.settings.state_dir
    done = drills("run", str(path), "--cell", url, "--state-dir", state, "--progress", "json")
    assert done.returncode == 0, done.stdout + done.stderr
    events = [json.loads(line) for line in done.stdout.splitlines()]
    assert [e["event"] for e in events] == [
        "run-start",
        "drill-start",
        *["step"] * 5,
        "drill-end",
        "run-end",
    ]
    assert events[0]["cell"]["url"] == url and events[0]["cell"]["fresh"] is False
    steps = [e for e in events if e["event"] == "step"]
    assert [s["kind"] for s in steps] == [
        "inject",
        "expect.safety",
        "clear",
        "inject",
        "expect.safety",
    ]
    assert steps[1]["outcome"] == "passed" and 0 <= steps[1]["reaction_ms"] <= 1000
    assert steps[1]["limit_ms"] == 1000
    assert events[-2]["outcome"] == "passed" and events[-1]["passed"] is True


def test_a_failed_expectation_exits_1_showing_expected_and_observed(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    path = tmp_path / "cannot.toml"
    path.write_text(CANNOT_HOLD)
    url, state = shared_cell.base_url, shared_cell.settings.state_dir
    report = tmp_path / "report"
    done = drills("run", str(path), "--cell", url, "--state-dir", state, "--report", str(report))
    assert done.returncode == 1, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    [failed] = [line for line in lines if "  2/3  " in line]
    assert failed.startswith("ended-while-estop  2/3  expect job id=J1 state=Ended within 600 ms")
    assert 'FAILED: expected {"id": "J1", "state": "Ended"}' in failed
    assert '"state": "Interrupted", "substate": "Suspended"' in failed
    assert any(line.startswith("ended-while-estop  3/3") and "SKIPPED" in line for line in lines)
    assert lines[-1] == f"1 drill(s): 0 passed, 1 failed, 0 errors; report in {report}"
    assert "Traceback" not in done.stderr
    # The report an auditor opens shows the same: the failed step, expected and observed.
    page = (report / "index.html").read_text()
    expected = page.split('<div class="expected">', 1)[1].split("</div>", 1)[0]
    observed = page.split('<div class="observed">', 1)[1].split("</div>", 1)[0]
    assert "Ended" in expected and "Suspended" not in expected
    assert "Interrupted" in observed and "Suspended" in observed
    assert "expect job id=J1 state=Ended within 600 ms" in page
    junit = (report / "junit.xml").read_text()
    assert '<failure message="step 2' in junit


def test_a_cell_that_is_not_simulated_is_refused_untouched(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    info = shared_cell.run_info()
    info["sim"] = False
    real = tmp_path / "real"
    real.mkdir()
    (real / "run.json").write_text(json.dumps(info))
    path = tmp_path / "quick.toml"
    path.write_text(QUICK)
    mock = mock_of(shared_cell)
    journal_before = journal_index(mock)
    done = drills("run", str(path), "--cell", shared_cell.base_url, "--state-dir", str(real))
    assert done.returncode == 2, done
    assert "is not simulated" in done.stderr and "Traceback" not in done.stderr
    # Nothing was touched: no fault injected, no command sent.
    status = mock.request({"op": "status"})
    assert status["faults"] == [] and journal_index(mock) == journal_before
    assert shared_cell.status()["safety"]["ok"] is True  # type: ignore[index]

    # A URL that is not the cell of that folder is refused as well.
    other = drills(
        "run",
        str(path),
        "--cell",
        "http://127.0.0.1:1",
        "--state-dir",
        shared_cell.settings.state_dir,
    )
    assert other.returncode == 2 and "is not the cell of" in other.stderr
    assert os.path.exists(Path(shared_cell.settings.state_dir) / "run.json")
