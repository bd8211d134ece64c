"""A service's log lines: every peer-controlled field cut, every line valid JSON and bounded,
and a log call that never waits for a pipe nobody reads."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cell._logging import LINE_CHARS, JsonLineFormatter

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]
MEGABYTE = 1_000_000


def _record(msg: str, args: object = None, exc: bool = False, **extra: object) -> logging.LogRecord:
    exc_info = None
    if exc:
        try:
            raise ValueError("job order " + "7" * MEGABYTE)
        except ValueError:
            exc_info = sys.exc_info()
    record = logging.LogRecord("asyncua.server", logging.WARNING, __file__, 1, msg, args, exc_info)  # type: ignore[arg-type]
    record.__dict__.update(extra)
    return record


def _line(record: logging.LogRecord) -> dict[str, object]:
    text = JsonLineFormatter("gateways.mes").format(record)
    assert len(text) <= LINE_CHARS
    entry = json.loads(text)
    assert isinstance(entry, dict)
    return entry


def test_a_megabyte_argument_is_cut_and_the_rest_of_the_message_kept() -> None:
    entry = _line(
        _record("OPC UA login refused for %r from %s: %s", ("u" * MEGABYTE, "10.0.0.9", "unknown"))
    )
    msg = str(entry["msg"])
    assert msg.startswith("OPC UA login refused for 'uuu")
    assert "…[cut 998000 chars]" in msg
    assert msg.endswith("from 10.0.0.9: unknown")
    assert entry["logger"] == "asyncua.server"


def test_every_extra_string_and_the_exception_are_cut() -> None:
    entry = _line(
        _record(
            "refused the unknown client certificate",
            exc=True,
            subject="," * MEGABYTE,
            fields={"job_order_id": "J" * MEGABYTE, "many": list(range(1_000))},
        )
    )
    assert str(entry["subject"]).endswith("…[cut 998000 chars]")
    fields = entry["fields"]
    assert isinstance(fields, dict)
    assert str(fields["job_order_id"]).endswith("…[cut 998000 chars]")
    assert fields["many"][-1] == "…[cut 950 items]"
    exc = str(entry["exc"])
    assert "Traceback" in exc and "ValueError: job order 777" in exc and "[cut " in exc


def test_a_message_too_long_as_a_whole_is_cut_as_a_whole() -> None:
    # Each field within its cap, but JSON escapes a control character to six characters.
    entry = _line(
        _record("%s", ("\x01" * 100_000,), **{f"k{i}": "\x02" * 1_999 for i in range(80)})
    )
    assert "[cut " in str(entry["msg"])
    assert str(entry["line_cut"]).startswith("this line was ")


def test_a_message_whose_arguments_do_not_fit_still_logs() -> None:
    entry = _line(_record("%d jobs for %s", ("many", "x" * MEGABYTE)))
    assert str(entry["msg"]).startswith("%d jobs for %s (arguments that do not fit it:")
    assert "[cut " in str(entry["msg"])


_BLOCKED_CHILD = textwrap.dedent(
    """
    import logging, sys
    from cell._logging import configure_logging
    configure_logging("gateways.mes")
    log = logging.getLogger("asyncua.server")
    for i in range(LINES):
        log.warning("request %d from %s", i, "x" * 1_000)
    print("logged", flush=True)
    sys.stdin.read()
    """
)


def test_a_log_call_never_waits_for_a_pipe_nobody_reads() -> None:
    lines = 20_000  # 20 MB: far more than the pipe and the writer's queue hold
    child = subprocess.Popen(
        [sys.executable, "-c", _BLOCKED_CHILD.replace("LINES", str(lines))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
    )
    try:
        # Nobody reads its stderr, yet every log call returns.
        assert child.stdout is not None
        assert child.stdout.readline() == b"logged\n"
        _out, err = child.communicate(b"", timeout=60)
    finally:
        child.kill()
        child.wait()
    entries = [json.loads(line) for line in err.decode().splitlines()]
    written = [e for e in entries if str(e["msg"]).startswith("request ")]
    reports = [e for e in entries if "dropped_lines" in e]
    assert reports, "the dropped lines are reported"
    assert reports[0]["msg"].endswith("log lines dropped: the log pipe did not take them in time")
    # Every line is either written or counted as dropped: none is lost silently.
    assert len(written) + sum(int(r["dropped_lines"]) for r in reports) == lines
