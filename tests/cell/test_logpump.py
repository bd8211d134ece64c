"""The launcher's log pump against real child processes: a megabyte line, lines that are not
JSON, and a child that writes faster than the pump's output takes; the child never blocks."""

from __future__ import annotations

import asyncio
import json
import os
import sys
import textwrap
from pathlib import Path

import pytest

from cell._logpump import HEAD_BYTES, LINE_BYTES, LogPump
from cell._logwriter import LineWriter

pytestmark = pytest.mark.timeout(120)


def _report(count: int) -> str:
    return json.dumps({"msg": f"{count} log lines dropped", "dropped_lines": count})


async def _pump(script: str, output: LineWriter) -> tuple[int, LogPump]:
    """Run `script` as a child, pump its stderr into `output`; its exit code and the pump."""
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-c", textwrap.dedent(script), stderr=asyncio.subprocess.PIPE
    )
    assert child.stderr is not None
    pump = LogPump("gateways.mes", [output])
    await asyncio.wait_for(pump.run(child.stderr), 60)
    return await asyncio.wait_for(child.wait(), 10), pump


def _entries(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


async def test_a_megabyte_line_is_cut_to_a_json_entry_and_the_pump_reads_on(tmp_path: Path) -> None:
    path = tmp_path / "mes.jsonl"
    output = LineWriter(os.open(path, os.O_WRONLY | os.O_CREAT), _report, close_fd=True)
    output.start()
    code, pump = await _pump(
        """
        import json, sys
        sys.stderr.write(json.dumps({"level": "info", "msg": "Store " + "J" * 1_000_000}) + "\\n")
        sys.stderr.write(json.dumps({"level": "info", "msg": "after"}) + "\\n")
        """,
        output,
    )
    output.close()
    assert code == 0
    cut, after = _entries(path)
    assert cut["level"] == "info" and cut["service"] == "gateways.mes"
    length = len(json.dumps({"level": "info", "msg": "Store " + "J" * 1_000_000}))
    assert cut["msg"] == f"a log line of {length} bytes, cut to its first {HEAD_BYTES}"
    assert cut["cut_bytes"] == length - HEAD_BYTES
    assert str(cut["head"]).startswith('{"level": "info", "msg": "Store JJJ')
    assert after == {"level": "info", "msg": "after"}
    assert pump.statistics()["cut_lines"] == 1


async def test_lines_that_are_not_json_become_json_entries(tmp_path: Path) -> None:
    path = tmp_path / "mes.jsonl"
    output = LineWriter(os.open(path, os.O_WRONLY | os.O_CREAT), _report, close_fd=True)
    output.start()
    code, _ = await _pump(
        """
        import sys
        sys.stderr.buffer.write(b"Traceback (most recent call last):\\n{not json\\n[1, 2]\\n")
        sys.stderr.buffer.write(b"\\xff\\xfe bad utf-8\\n" + b"\\x01" * 100_000 + b"\\nno newline")
        """,
        output,
    )
    output.close()
    assert code == 0
    entries = _entries(path)
    assert [e["msg"] for e in entries[:4]] == [
        "Traceback (most recent call last):",
        "{not json",
        "[1, 2]",
        "\ufffd\ufffd bad utf-8",
    ]
    assert all(e["level"] == "error" and e["service"] == "gateways.mes" for e in entries)
    # 100 kB of control characters: JSON would make them 600 kB, so the line is cut.
    assert entries[4]["cut_bytes"] == 100_000 - HEAD_BYTES
    assert entries[5]["msg"] == "no newline"
    assert all(len(line) <= LINE_BYTES for line in path.read_text().splitlines())


class _BrokenOnce(LineWriter):
    """An output whose first line fails, as a bug in the pump's output would."""

    def put(self, line: str | bytes) -> bool:
        if not getattr(self, "failed", False):
            self.failed = True
            raise RuntimeError("the output broke")
        return super().put(line)


async def test_an_error_in_the_output_is_logged_once_and_the_pump_reads_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "mes.jsonl"
    output = _BrokenOnce(os.open(path, os.O_WRONLY | os.O_CREAT), _report, close_fd=True)
    output.start()
    code, pump = await _pump(
        """
        import sys
        for i in range(3):
            sys.stderr.write('{"msg": "line %d"}\\n' % i)
        sys.stderr.write("x" * 2_000_000 + "\\n")
        """,
        output,
    )
    output.close()
    assert code == 0
    assert [e["msg"] for e in _entries(path)[:2]] == ["line 1", "line 2"]
    assert _entries(path)[2]["cut_bytes"] == 2_000_000 - HEAD_BYTES
    failures = [r for r in caplog.records if "log pump of gateways.mes failed" in r.getMessage()]
    assert len(failures) == 1
    assert pump.statistics()["errors"] == 1


async def test_a_child_writing_faster_than_the_output_takes_never_blocks(tmp_path: Path) -> None:
    # The output is a pipe nobody reads until the child is done: the pump drops and counts.
    read_end, write_end = os.pipe()
    output = LineWriter(write_end, _report, queue_bytes=256 * 1024, close_fd=True)
    output.start()
    lines = 50_000
    code, pump = await _pump(
        f"""
        import sys
        for i in range({lines}):
            sys.stderr.write('{{"level": "info", "msg": "line %d %s"}}\\n' % (i, "x" * 400))
        """,
        output,
    )
    assert code == 0  # it wrote 20 MB and exited: its writes never blocked
    reader = asyncio.get_running_loop().run_in_executor(None, _read_all, read_end)
    output.close(10)
    entries = [json.loads(line) for line in (await reader).splitlines()]
    written = [e for e in entries if str(e["msg"]).startswith("line ")]
    dropped = sum(int(str(e["dropped_lines"])) for e in entries if "dropped_lines" in e)
    assert dropped > 0
    assert len(written) + dropped == lines
    assert pump.statistics()["lines"] == lines


def _read_all(fd: int) -> str:
    chunks = []
    while chunk := os.read(fd, 1 << 16):
        chunks.append(chunk)
    os.close(fd)
    return b"".join(chunks).decode()
