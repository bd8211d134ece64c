"""The launcher's drill bench: library drills by name, one run at a time, progress bounded in
memory, three report files and nothing else, the runner ended on cancel and on close.

The runner here is a stand-in program (`drills_standin.py`) with the real one's command line
and progress lines; the end-to-end test with the real runner is tests/web/test_drills_page.py.
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import capnp
import pytest

from cell import _schema as schema
from cell._drillcaps import DrillBenchClient, DrillBenchServer, LibraryUnavailable, StartRefusal
from cell._errors import CapabilityError
from cell._launcher_drills import MAX_KEPT_LINES, DrillHost

STANDIN = Path(__file__).with_name("drills_standin.py")
URL = "http://127.0.0.1:8080"


@pytest.fixture
def recorded() -> list[tuple[str, str, dict[str, object]]]:
    """What the host wrote to the ledger."""
    return []


@pytest.fixture
async def host(
    tmp_path: Path, recorded: list[tuple[str, str, dict[str, object]]]
) -> AsyncIterator[DrillHost]:
    """A drill host on the stand-in runner, its state folder in tmp_path."""

    async def record(action: str, result: str, parameters: dict[str, object]) -> None:
        recorded.append((action, result, parameters))

    bench = DrillHost(
        console_url=URL,
        state_dir=tmp_path,
        runner=(sys.executable, str(STANDIN)),
        record=record,
        cancel_grace_s=2.0,
    )
    try:
        yield bench
    finally:
        await bench.aclose()


async def _all_lines(host: DrillHost, run_id: str, timeout_s: float = 20.0) -> list[dict]:  # type: ignore[type-arg]
    """Poll as the console does until the run is finished; every line, parsed."""
    lines: list[dict] = []  # type: ignore[type-arg]
    since = 0
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        page = await host.progress(run_id, since)
        assert page.known
        lines += [json.loads(line) for line in page.lines]
        since = page.next_index
        if page.finished:
            return lines
        assert asyncio.get_running_loop().time() < deadline, "the run did not finish"
        if not page.lines:
            await asyncio.sleep(0.02)


async def test_the_library_is_the_runners_list(host: DrillHost) -> None:
    drills = await host.library()

    assert [d.name for d in drills] == ["estop-mid-cycle", "failing", "slow", "noisy"]
    assert "e-stop" in drills[0].description


async def test_a_run_relays_every_progress_line_and_serves_its_report(
    host: DrillHost, tmp_path: Path, recorded: list[tuple[str, str, dict[str, object]]]
) -> None:
    answer = await host.start(("estop-mid-cycle",))
    assert answer.started, answer.detail

    lines = await _all_lines(host, answer.run_id)

    assert [line["event"] for line in lines] == [
        "run-start",
        "drill-start",
        "step",
        "step",
        "drill-end",
        "run-end",
    ]
    assert lines[3]["outcome"] == "passed" and lines[3]["reaction_ms"] == 42.5
    page = await host.progress(answer.run_id, 0)
    assert page.finished and page.exit_code == 0
    # The runner got the console's URL, the state folder, a report folder of the run's own and
    # the names after `--`, so no name is ever read as an option.
    report_dir = tmp_path / "drill-reports" / answer.run_id
    argv = json.loads((report_dir / "argv.json").read_text())
    assert argv == [
        "run",
        "--cell",
        URL,
        "--state-dir",
        str(tmp_path),
        "--report",
        str(report_dir),
        "--progress",
        "json",
        "--",
        "/opt/standin/drills/library/estop-mid-cycle.toml",
    ]
    index = await host.report(answer.run_id, "index.html")
    assert index.found and index.content.startswith(b"<!doctype html>")
    assert (await host.report(answer.run_id, "junit.xml")).found
    assert json.loads((await host.report(answer.run_id, "report.json")).content) == {"passed": True}
    assert [(a, r) for a, r, _ in recorded] == [
        ("drill.run_start", "started"),
        ("drill.run_end", "passed"),
    ]
    assert recorded[0][2] == {"run": answer.run_id, "drills": ["estop-mid-cycle"]}


async def test_a_failed_drill_ends_the_run_with_exit_status_1(host: DrillHost) -> None:
    answer = await host.start(("estop-mid-cycle", "failing"))

    lines = await _all_lines(host, answer.run_id)

    ends = [(line["drill"], line["outcome"]) for line in lines if line["event"] == "drill-end"]
    assert ends == [("estop-mid-cycle", "passed"), ("failing", "failed")]
    assert (await host.progress(answer.run_id, 0)).exit_code == 1


async def test_only_library_names_are_run(host: DrillHost, tmp_path: Path) -> None:
    for names in (("../../bin/sh",), ("--cell=http://elsewhere",), ("estop-mid-cycle", "x"), ()):
        answer = await host.start(names)
        assert answer.refusal is StartRefusal.UNKNOWN_DRILL, names
        assert answer.run_id == ""

    assert not (tmp_path / "drill-reports").exists(), "a refused start ran the runner"
    assert (await host.current()).run_id == ""


async def test_one_run_at_a_time_and_a_cancel_ends_it(host: DrillHost) -> None:
    slow = await host.start(("slow",))
    assert slow.started

    second = await host.start(("estop-mid-cycle",))

    assert second.refusal is StartRefusal.BUSY
    assert slow.run_id in second.detail
    current = await host.current()
    assert current.running and current.run_id == slow.run_id and current.names == ("slow",)
    # Once the runner is under way (its signal handler set), a cancel lets it end its run.
    await _until_lines(host, slow.run_id, 3)
    assert await host.cancel(slow.run_id)
    lines = await _all_lines(host, slow.run_id)
    assert lines[-1]["event"] == "run-end" and lines[-1]["passed"] is False
    assert not (await host.current()).running
    assert not await host.cancel(slow.run_id), "a finished run cannot be cancelled again"
    # Free again.
    assert (await host.start(("estop-mid-cycle",))).started


async def test_a_runner_that_ignores_sigint_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "stubborn.py"
    script.write_text(
        "import json, signal, sys, time\n"
        "if sys.argv[1] == 'list':\n"
        "    print(json.dumps([{'name': 'stubborn', 'file': 'x.toml', 'description': ''}]))\n"
        "    sys.exit(0)\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        "print(json.dumps({'event': 'run-start', 'drills': ['stubborn']}), flush=True)\n"
        "time.sleep(600)\n"
    )
    bench = DrillHost(
        console_url=URL,
        state_dir=tmp_path,
        runner=(sys.executable, str(script)),
        cancel_grace_s=0.3,
    )
    try:
        answer = await bench.start(("stubborn",))
        assert answer.started, answer.detail
        await _until_lines(bench, answer.run_id, 1)
        pid = bench.statistics()["runner_pid"]
        assert isinstance(pid, int)

        assert await bench.cancel(answer.run_id)

        page = await bench.progress(answer.run_id, 0)
        assert page.finished and page.exit_code == -9
        assert not _alive(pid)
    finally:
        await bench.aclose()


async def test_closing_the_host_ends_a_run_going_on(host: DrillHost) -> None:
    answer = await host.start(("slow",))
    await _until_lines(host, answer.run_id, 3)
    pid = host.statistics()["runner_pid"]
    assert isinstance(pid, int)

    await host.aclose()

    assert not _alive(pid)
    assert (await host.start(("estop-mid-cycle",))).refusal is StartRefusal.UNAVAILABLE
    assert (await host.progress(answer.run_id, 0)).finished


async def test_progress_is_bounded_in_memory_and_keeps_only_progress_objects(
    host: DrillHost,
) -> None:
    answer = await host.start(("noisy",))
    # Nobody reads while it runs: only the newest lines are kept.
    deadline = asyncio.get_running_loop().time() + 20.0
    while not (await host.progress(answer.run_id, 10**9)).finished:
        assert asyncio.get_running_loop().time() < deadline, "the run did not finish"
        await asyncio.sleep(0.05)

    page = await host.progress(answer.run_id, 0)
    lines = await _all_lines(host, answer.run_id)

    assert page.first_index > 0, "older lines should have been dropped"
    assert len(lines) == MAX_KEPT_LINES
    assert all(len(json.dumps(line)) < 10_000 for line in lines), "the 200 kB line was kept"
    assert all(isinstance(line, dict) and "event" in line for line in lines)
    assert lines[-1]["event"] == "run-end"
    assert host.statistics()["dropped_lines"] == 2  # the oversized line and the one not JSON


async def test_only_the_three_report_files_of_a_run_folder(host: DrillHost, tmp_path: Path) -> None:
    answer = await host.start(("estop-mid-cycle",))
    await _all_lines(host, answer.run_id)
    (tmp_path / "secret.txt").write_text("not for the console")

    for run_id, file in (
        (answer.run_id, "argv.json"),
        (answer.run_id, "../../secret.txt"),
        ("..", "index.html"),
        (f"{answer.run_id}/..", "index.html"),
        ("20991231T000000Z-abcdef", "index.html"),
    ):
        got = await host.report(run_id, file)
        assert not got.found and got.content == b"", (run_id, file)
        assert got.detail


async def test_a_library_that_cannot_be_read_refuses_the_start(tmp_path: Path) -> None:
    script = tmp_path / "broken.py"
    script.write_text("import sys\nprint('no drills here', file=sys.stderr)\nsys.exit(2)\n")
    bench = DrillHost(console_url=URL, state_dir=tmp_path, runner=(sys.executable, str(script)))

    answer = await bench.start(("estop-mid-cycle",))

    assert answer.refusal is StartRefusal.UNAVAILABLE
    assert "no drills here" in answer.detail
    await bench.aclose()


async def test_the_capability_carries_the_bench(host: DrillHost) -> None:
    async with capnp.kj_loop():
        client = DrillBenchClient(schema.drills.DrillBench._new_client(DrillBenchServer(host)))

        drills = await client.library()
        refused = await client.start(("nope",))
        answer = await client.start(("estop-mid-cycle",))
        since = 0
        events: list[str] = []
        while True:
            page = await client.progress(answer.run_id, since)
            events += [json.loads(line)["event"] for line in page.lines]
            since = page.next_index
            if page.finished:
                break
            await asyncio.sleep(0.02)
        report = await client.report(answer.run_id, "index.html")
        unknown = await client.progress("nope", 0)
        current = await client.current()

    assert drills[0].name == "estop-mid-cycle"
    assert refused.refusal is StartRefusal.UNKNOWN_DRILL and "nope" in refused.detail
    assert events[0] == "run-start" and events[-1] == "run-end"
    assert report.found and b"report" in report.content
    assert not unknown.known
    assert current.run_id == answer.run_id and not current.running


async def _until(predicate, timeout_s: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate():
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.02)


async def _until_lines(host: DrillHost, run_id: str, count: int) -> None:
    deadline = asyncio.get_running_loop().time() + 10.0
    while (await host.progress(run_id, 0)).next_index < count:
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("sim", [True, False], ids=["sim", "not-sim"])
async def test_the_launcher_grants_the_bench_to_its_holder_in_sim_only(
    tmp_path: Path, sim: bool
) -> None:
    # The launcher's own side of a service connection, for a row holding only the bench.
    from cell._authority import LAUNCHER, Grant, ServiceSpec
    from cell._config import Settings
    from cell._launcher import Launcher
    from cell._launcher_host import Instance, _Host

    row = ServiceSpec(
        name="web",
        module="web",
        holds=(Grant("drillBench", LAUNCHER, sim_only=True),),
        serves=(),
        network="none",
        purpose="test",
    )
    launcher = Launcher(Settings(sim=sim, state_dir=str(tmp_path)), table=(row,))
    async with capnp.kj_loop():
        host = schema.host.ServiceHost._new_client(_Host(launcher, Instance(row, 1)))
        caps = (await host.grants()).caps
        if sim:
            bench = DrillBenchClient(caps.drillBench)
            assert (await bench.current()).run_id == ""
            assert (await host.regrant("drillBench")).caps._has("drillBench")
            # Cut when its holder ends, like every grant.
            assert await launcher._grants.revoke_for("web", "web exited with code 1") == 2
            with pytest.raises(CapabilityError, match="revoked"):
                await bench.current()
        else:
            assert not caps._has("drillBench")
            with pytest.raises(capnp.KjException, match="holds no 'drillBench'"):
                await host.regrant("drillBench")


async def test_a_library_that_cannot_be_read_says_why_over_the_capability(tmp_path: Path) -> None:
    bench = DrillHost(console_url=URL, state_dir=tmp_path, runner=(sys.executable, "-c", "1/0"))
    async with capnp.kj_loop():
        client = DrillBenchClient(schema.drills.DrillBench._new_client(DrillBenchServer(bench)))
        with pytest.raises(LibraryUnavailable, match="ZeroDivisionError"):
            await client.library()
    await bench.aclose()
