"""A seeded, bounded PLC-side fuzzer against a real cell (Modbus) and the real mock (OPC UA):
the mock PLC answers the PLC gateway with garbage, and the gateway must hold safety NOT OK,
never crash, and come back when it ends.

Each phase draws one hostile answer (or two at once) from the mock's fault kinds: status blocks
of random words, all zeros or all ones; reads answered one register short or long, with half a
register, a byte count that lies, or no registers; storms of Modbus exceptions with random
codes (every request, half or a fifth of them, alone or while every served read is garbage or
of the wrong length); a fixed exception; cut frames; a corrupt inverse copy, STATUS_VALID clear
or an unknown map version. It is
injected through the mock's control socket, then for `HOLD_S` the safety is read as the console
shows it (GET /api/status as a viewer) and must be NOT OK at every read; then the faults are
cleared and the cell must be safe again (with the physical reset pressed when the PLC latched
one, as an operator would). Throughout, the PLC gateway keeps its pid (no restart) and no
service's log holds a traceback.

The OPC UA link gets the phases its face can carry (garbage and corrupt images, cut frames)
with the link and poller in the test's process on the real mock: the safety is what the poller
publishes after every poll, no snapshot may say OK while a fault is held, the poller still polls
at the end and no log record carries a traceback. (A cell of its own would add ~20 s of start
under load for the same gateway code.)

The seed is printed; it is fixed for CI and `CELL_FUZZ_SEED` changes it (`CELL_FUZZ_PLC_PHASES`
and `CELL_FUZZ_PLC_OPCUA_PHASES` the number of phases). A failure names the seed, the phase and
what was seen. Measured on the 2-core machine under load: the Modbus run 20 s after a cell
start of 7-25 s, the OPC UA run 13 s.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell import CellStatus, SafetySnapshot, Settings, SystemClock
from gateways.plc import OpcUaPlcLink, PlcPoller
from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for
from tests.gateways.plc.conftest import eventually, launch_mock_plc
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(300)

SEED = int(os.environ.get("CELL_FUZZ_SEED", "1207"))
# Phases per PLC link: every kind of hostile answer it can carry once, then random draws.
PHASES = {
    "modbus": int(os.environ.get("CELL_FUZZ_PLC_PHASES", "17")),
    "opcua": int(os.environ.get("CELL_FUZZ_PLC_OPCUA_PHASES", "6")),
}
# How long each hostile answer is held while the console's safety is read.
HOLD_S = 1.0
READ_EVERY_S = 0.03
# How long the gateway may take to notice (the data-age limit is 500 ms in these cells).
NOTICE_S = 5.0
RECOVER_S = 15.0
Fault = tuple[str, dict[str, object]]
# What a latch leaves when every fault is gone: the physical reset clears it.
LATCHED = {"safety_reset_required", "safe_outputs_off"}


def _menu(rng: random.Random, protocol: str) -> list[list[Fault]]:
    """Every kind of hostile answer the protocol can carry, arguments drawn from `rng`."""
    seed = rng.randrange(65536)
    menu: list[list[Fault]] = [
        [("garbage-image", {"variant": "random", "seed": seed})],
        [("garbage-image", {"variant": "zeros"})],
        [("garbage-image", {"variant": "ones"})],
        [("truncate", {"cut_bytes": rng.randrange(1, 12)})],
        [("corrupt-image", {"variant": rng.choice(("inverse", "invalid", "version"))})],
        [
            ("garbage-image", {"variant": "random", "seed": seed}),
            ("truncate", {"cut_bytes": 1}),
        ],
    ]
    if protocol == "modbus":  # Modbus answers only: the OPC UA face has no frames to bend
        menu += [
            [("wrong-length", {"variant": variant})]
            for variant in ("short", "long", "odd", "lying", "empty")
        ]
        menu += [
            [("exception-storm", {"rate": 1.0, "seed": seed})],
            [
                ("exception-storm", {"rate": 0.5, "seed": seed}),
                ("garbage-image", {"variant": "random", "seed": seed}),
            ],
            [
                ("exception-storm", {"rate": 0.5, "seed": seed}),
                ("wrong-length", {"variant": rng.choice(("short", "long", "lying"))}),
            ],
            [("modbus-exception", {"code": rng.choice((1, 2, 3, 4, 5, 6, 8, 10, 11))})],
            # Partial storms alone: the good, fresh images between the refusals must not read
            # OK either (the gateway's steady hold, plc_link_unsteady).
            [("exception-storm", {"rate": 0.5, "seed": seed})],
            [("exception-storm", {"rate": 0.2, "seed": seed})],
        ]
    return menu


def _phases(rng: random.Random, protocol: str, count: int) -> list[list[Fault]]:
    """Every entry of the menu once in a shuffled order, then random draws, `count` in all."""
    phases = _menu(rng, protocol)
    rng.shuffle(phases)
    while len(phases) < count:
        phases.append(rng.choice(_menu(rng, protocol)))
    return phases[:count]


@pytest.fixture
def fuzz_settings(tmp_path: Path) -> Settings:
    """A cell of its own: the phases leave the PLC in states other tests do not expect."""
    return make_sim_settings(tmp_path / "state")


@pytest.fixture
def fuzz_cell(fuzz_settings: Settings, tmp_path: Path) -> Iterator[RunningCell]:
    """`cell run --sim` for the fuzzer."""
    with start_cell(fuzz_settings, tmp_path / "cell-run.log") as cell:
        yield cell


def _safety(cell: RunningCell) -> dict[str, Any]:
    safety = cell.status()["safety"]
    assert isinstance(safety, dict)
    return safety


def _gateway(cell: RunningCell) -> tuple[int, int]:
    """The PLC gateway's pid and generation, from the launcher's run file."""
    service = cell.run_info()["services"]["gateways.plc"]  # type: ignore[index]
    return int(service["pid"]), int(service["generation"])


def _tracebacks(cell: RunningCell) -> list[str]:
    logs = Path(cell.settings.state_dir) / "logs"
    return [
        f"{path.name}: {line[:1500]}"
        for path in sorted(logs.glob("*.jsonl"))
        for line in path.read_text(errors="replace").splitlines()
        if "Traceback" in line
    ]


def _safe_again(cell: RunningCell, plc: MockPlc) -> bool:
    safety = _safety(cell)
    if safety["ok"]:
        return True
    if safety["reasons"] and set(safety["reasons"]) <= LATCHED:
        plc.request({"op": "inject", "kind": "safety-reset", "args": {}})
    return False


def test_the_gateway_holds_safety_not_ok_through_hostile_modbus_answers_and_recovers(
    fuzz_cell: RunningCell,
) -> None:
    cell = fuzz_cell
    plc = MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)
    protocol = "modbus"
    rng = random.Random(f"{SEED}:{protocol}")
    phases = _phases(rng, protocol, PHASES[protocol])
    print(f"\nPLC fuzzer ({protocol}): CELL_FUZZ_SEED={SEED}, {len(phases)} phases of {HOLD_S} s")
    wait_for(lambda: _safety(cell)["ok"], 20, interval_s=0.1, what="safe at start")
    gateway = _gateway(cell)
    started = time.monotonic()
    reads = 0
    for phase, faults in enumerate(phases):
        what = f"seed {SEED} {protocol} phase {phase} {faults}"
        for kind, args in faults:
            plc.inject(kind, **args)
        wait_for(lambda: not _safety(cell)["ok"], NOTICE_S, interval_s=0.02, what=f"{what}: NOT OK")
        seen: set[str] = set()
        hold_until = time.monotonic() + HOLD_S
        while time.monotonic() < hold_until:
            safety = _safety(cell)
            reads += 1
            assert not safety["ok"], f"{what}: the console showed safety OK: {safety}"
            seen.update(safety["reasons"])
            time.sleep(READ_EVERY_S)
        plc.clear(everything=True)
        wait_for(lambda: _safe_again(cell, plc), RECOVER_S, interval_s=0.1, what=f"{what}: OK")
        print(f"  phase {phase:2} {faults}: NOT OK ({', '.join(sorted(seen))}), then OK")
        assert _gateway(cell) == gateway, f"{what}: the PLC gateway restarted"
        assert not _tracebacks(cell), f"{what}:\n" + "\n".join(_tracebacks(cell)[:5])
    took_s = time.monotonic() - started
    print(f"PLC fuzzer ({protocol}): {len(phases)} phases, {reads} safety reads, {took_s:.1f} s")


async def test_the_opcua_link_holds_safety_not_ok_through_hostile_values_and_recovers(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The same phases on the OPC UA link (the faults its face carries: garbage and corrupt
    images, cut frames), with the link and poller in this process on the real mock: the safety
    is what the poller publishes to its consumers after every poll, and it must be NOT OK in
    every snapshot while a fault is held."""
    caplog.set_level(logging.WARNING)
    rng = random.Random(f"{SEED}:opcua")
    phases = _phases(rng, "opcua", PHASES["opcua"])
    print(f"\nPLC fuzzer (opcua): CELL_FUZZ_SEED={SEED}, {len(phases)} phases of {HOLD_S} s")
    published: list[SafetySnapshot] = []

    async def on_safety(snapshot: SafetySnapshot) -> None:
        published.append(snapshot)

    async def on_status(status: CellStatus) -> None:
        pass

    clock = SystemClock()
    started = time.monotonic()
    async with launch_mock_plc(tmp_path / "mockplc.log", opcua_port=0) as mock:
        plc = MockPlc(str(mock.control_path), mock.host, mock.port)
        async with (
            OpcUaPlcLink(mock.opcua_endpoint, clock=clock, allow_no_security=True) as link,
            PlcPoller(
                link, clock, source=link.address, on_safety=on_safety, on_status=on_status
            ) as poller,
        ):
            await eventually(lambda: poller.safety.ok, timeout_s=10.0, what="safe at start")
            for phase, faults in enumerate(phases):
                what = f"seed {SEED} opcua phase {phase} {faults}"
                for kind, args in faults:
                    await asyncio.to_thread(plc.inject, kind, **args)
                await eventually(
                    lambda: not poller.safety.ok, timeout_s=NOTICE_S, what=f"{what}: NOT OK"
                )
                held_from = len(published)
                await asyncio.sleep(HOLD_S)
                held = published[held_from:]
                assert held, f"{what}: no safety published for {HOLD_S} s"
                assert not any(s.ok for s in held), f"{what}: published OK while held"
                seen = {reason.value for s in held for reason in s.reasons}
                await asyncio.to_thread(plc.clear, everything=True)
                await eventually(
                    lambda: _poller_safe_again(poller, plc),
                    timeout_s=RECOVER_S,
                    what=f"{what}: OK",
                    interval_s=0.1,
                )
                print(f"  phase {phase:2} {faults}: NOT OK ({', '.join(sorted(seen))}), then OK")
            polls = poller.statistics().polls
            await eventually(
                lambda: poller.statistics().polls > polls, timeout_s=2.0, what="still polling"
            )
    with_traceback = [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.exc_info]
    assert not with_traceback, with_traceback[:5]
    took_s = time.monotonic() - started
    print(f"PLC fuzzer (opcua): {len(phases)} phases, {len(published)} snapshots, {took_s:.1f} s")


def _poller_safe_again(poller: PlcPoller, plc: MockPlc) -> bool:
    safety = poller.safety
    if safety.ok:
        return True
    if safety.reasons and {r.value for r in safety.reasons} <= LATCHED:
        plc.request({"op": "inject", "kind": "safety-reset", "args": {}})
    return False
