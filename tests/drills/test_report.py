"""The drill reports as files: report.json round-trips, junit.xml is what CI reads, index.html
holds no URL and escapes what came from drill files and the cell."""

from __future__ import annotations

import dataclasses
import json
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path

import pytest

from drills._report import (
    REPORT_FORMAT,
    ReportFormatError,
    run_from_json,
    run_to_json,
    write_report,
)
from drills._results import Lane, Outcome, RunResult, StepResult, TimelineEvent

from .report_support import XSS, estop_drill, sample_run


def _written(tmp_path: Path, run: RunResult | None = None) -> Path:
    directory = tmp_path / "report"
    write_report(run or sample_run(), directory)
    return directory


# ----------------------------------------------------------------------------- report.json


def test_report_json_reads_back_as_the_same_run(tmp_path: Path) -> None:
    run = sample_run()
    directory = _written(tmp_path, run)

    data = json.loads((directory / "report.json").read_text(encoding="utf-8"))

    assert run_from_json(data) == run
    assert run_from_json(json.loads(json.dumps(run_to_json(run)))) == run


def test_report_json_names_its_format_and_writes_enums_as_their_values(tmp_path: Path) -> None:
    data = json.loads((_written(tmp_path) / "report.json").read_text(encoding="utf-8"))

    assert data["format"] == REPORT_FORMAT == "cell-drill-report/1"
    assert data["passed"] is False
    assert [d["outcome"] for d in data["drills"]] == ["passed", "failed", "error"]
    estop = data["drills"][0]
    assert list(estop) == [
        "name", "file", "description", "started_at", "duration_ms", "outcome", "message",
        "steps", "timeline", "ledger",
    ]  # fmt: skip
    assert estop["steps"][1]["reaction_ms"] == 14.0
    assert estop["steps"][1]["limit_ms"] == 1000
    assert {e["lane"] for e in estop["timeline"]} == {lane.value for lane in Lane}
    assert estop["ledger"] == {
        "first_seq": 1201, "last_seq": 1234, "entries": 34, "verified": True, "verify_reason": "",
    }  # fmt: skip
    assert data["drills"][2]["ledger"] is None


def test_values_json_cannot_hold_are_written_as_json_can() -> None:
    # What the cell sent may hold a tuple or a non-JSON value; the report is still written.
    drill = estop_drill()
    odd = dataclasses.replace(
        drill,
        timeline=(TimelineEvent(5.0, Lane.ALARM, "x", {"keys": ("a", "b"), "raw": b"\x01"}),),
    )
    run = dataclasses.replace(sample_run(), drills=(odd,))

    text = json.dumps(run_to_json(run), allow_nan=False)

    assert json.loads(text)["drills"][0]["timeline"][0]["detail"] == {
        "keys": ["a", "b"],
        "raw": "b'\\x01'",
    }


def test_a_report_of_another_format_is_refused() -> None:
    data = run_to_json(sample_run())

    with pytest.raises(ReportFormatError, match="cell-drill-report/1"):
        run_from_json({**data, "format": "cell-drill-report/0"})
    broken = json.loads(json.dumps(data))
    broken["drills"][0]["steps"][0]["outcome"] = "maybe"
    with pytest.raises(ReportFormatError, match="maybe"):
        run_from_json(broken)


def test_writing_again_replaces_the_files_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    directory = _written(tmp_path)
    first = (directory / "index.html").read_text(encoding="utf-8")
    only_estop = dataclasses.replace(sample_run(), drills=(estop_drill(),))

    write_report(only_estop, directory)

    assert sorted(p.name for p in directory.iterdir()) == ["index.html", "junit.xml", "report.json"]
    second = (directory / "index.html").read_text(encoding="utf-8")
    assert second != first
    assert "PASSED" in second and "1 of 1 drills passed" in second
    assert (directory / "report.json").stat().st_mode & 0o444 == 0o444


# ----------------------------------------------------------------------------- junit.xml


def test_junit_has_one_test_case_per_drill_with_its_verdict(tmp_path: Path) -> None:
    root = ET.parse(_written(tmp_path) / "junit.xml").getroot()

    assert root.tag == "testsuites"
    (suite,) = root.findall("testsuite")
    assert suite.get("name") == "drills"
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("3", "1", "1")
    cases = suite.findall("testcase")
    assert [(c.get("classname"), c.get("name"), c.get("time")) for c in cases] == [
        ("drills", "estop-mid-cycle", "2.005"),
        ("drills", "power-loss-ends-job", "1.562"),
        ("drills", "kill-plc-gateway", "10.012"),
    ]
    passed, failed, errored = cases
    assert passed.find("failure") is None and passed.find("error") is None
    failure = failed.find("failure")
    assert failure is not None and failed.find("error") is None
    assert failure.get("message", "").startswith("step 3: job j2 is Interrupted/Suspended")
    assert '"state": "Ended"' in (failure.text or "")
    assert '"substate": "Suspended"' in (failure.text or "")
    assert 'state: expected "Ended", observed "Interrupted"' in (failure.text or "")
    error = errored.find("error")
    assert error is not None and errored.find("failure") is None
    assert "not seen Running within 10 s" in error.get("message", "")


def test_junit_system_out_carries_the_step_lines(tmp_path: Path) -> None:
    root = ET.parse(_written(tmp_path) / "junit.xml").getroot()
    estop = root.find("testsuite/testcase[@name='estop-mid-cycle']")
    assert estop is not None

    out = estop.findtext("system-out") or ""

    lines = out.splitlines()
    assert len(lines) == 1 + 12 + 1  # the drill, its steps, the ledger
    assert "inject estop → safety ok=false in 14 ms; limit 1000 ms" in lines[2]
    assert "ledger seq 1201..1234 (34 entries), verified" in lines[-1]


def test_junit_escapes_what_came_from_files_and_the_cell(tmp_path: Path) -> None:
    name = "drill <a> & \"b\" 'c'"
    step = StepResult(
        1, 3, "expect.alarm", "expect alarm x]]>y active=true", Outcome.FAILED, 0.0, 10.0,
        expected={"key": "x]]>y"}, observed={"text": "bell\x07 <&> \x00"}, limit_ms=10,
        message="alarm x]]>y is not active <&>\x1b[0m",
    )  # fmt: skip
    drill = dataclasses.replace(
        estop_drill(), name=name, outcome=Outcome.FAILED, steps=(step,), description=XSS
    )
    run = dataclasses.replace(sample_run(), drills=(drill,))

    root = ET.parse(_written(tmp_path, run) / "junit.xml").getroot()

    case = root.find("testsuite/testcase")
    assert case is not None and case.get("name") == name
    failure = case.find("failure")
    assert failure is not None
    # XML 1.0 cannot hold a control character: the one in the message is replaced, those in
    # observed values are JSON-escaped.
    assert failure.get("message") == "step 1: alarm x]]>y is not active <&>\ufffd[0m"
    assert '"text": "bell\\u0007 <&> \\u0000"' in (failure.text or "")


# ----------------------------------------------------------------------------- index.html


class _PageOutline(HTMLParser):
    """What a page refers to and what elements it holds."""

    def __init__(self) -> None:
        super().__init__()
        self.references: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("href", "src", "srcset", "action", "xlink:href", "poster", "data"):
                self.references.append(value or "")


def _outline(html_text: str) -> _PageOutline:
    outline = _PageOutline()
    outline.feed(html_text)
    outline.close()
    return outline


def test_the_page_refers_to_nothing_outside_itself(tmp_path: Path) -> None:
    page = (_written(tmp_path) / "index.html").read_text(encoding="utf-8")
    outline = _outline(page)

    assert outline.references  # the summary links to each drill's section
    assert all(ref.startswith("#") for ref in outline.references), outline.references
    assert "url(" not in page and "@import" not in page
    assert "script" not in outline.tags and "link" not in outline.tags
    assert page.startswith('<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">')


def test_drill_text_stays_text_in_the_page(tmp_path: Path) -> None:
    page = (_written(tmp_path) / "index.html").read_text(encoding="utf-8")

    assert XSS not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<b>bold</b>" not in page
    assert _outline(page).tags.count("script") == 0


def test_the_page_prints_each_reaction_and_the_failed_step(tmp_path: Path) -> None:
    page = (_written(tmp_path) / "index.html").read_text(encoding="utf-8")

    # Built from cause, summary, reaction and limit when the runner left no sentence...
    assert "inject estop → safety ok=false in 14 ms; limit 1000 ms" in page
    assert "inject estop → robot mode=safety-stop in 22 ms; limit 500 ms" in page
    # ...and the runner's own sentence when it wrote one.
    assert "inject estop → job j1 Interrupted/Held in 340 ms; limit 2000 ms" in page
    assert "no_command held throughout 500 ms" in page
    assert "<strong>FAILED</strong> · 1 of 3 drills passed" in page
    assert "NOT VERIFIED</span>: entry 1239: MAC does not match" in page
    assert "is not a safety function" in page and "simulated cell" in page
