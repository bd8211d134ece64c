"""Honest answers to the MES, against a real `cell run --sim`.

- A Store the jobs service is slow to answer (the `[sim] jobs_submit_delay_s` test hook) is
  answered Good once it is stored, the connection's reads going on meanwhile, and the job is
  listed once; a Store the jobs service answers only after the client's request timeout is
  answered "unable to accept" (bit 4 alone), and the job it stored after all is withdrawn.
- 1,000 job orders at the documented field limits (JobOrderLimits: every text at its byte
  limit, 32 parameters) read whole as JobOrderList with node-opcua's default client settings
  and with asyncua's default client.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua

from cell import JOB_ORDER_LIMITS
from tests.conftest import ROOT, RunningCell, make_sim_settings, start_cell
from tests.gateways.mes.mes_support import (
    RS_OK,
    RS_UNABLE_TO_ACCEPT,
    Mes,
    comments,
    connect,
    eventually,
    job_order,
    return_status,
)

pytestmark = pytest.mark.timeout(300)

SUBMIT_DELAY_S = 1.5
NODE_CLIENT = ROOT / "share" / "node-opcua" / "node_modules"
NODE_SCRIPT = Path(__file__).parent / "node" / "read_lists.js"


@pytest.fixture(scope="module")
def slow_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """A cell whose jobs service waits SUBMIT_DELAY_S before it stores a job order."""
    folder = tmp_path_factory.mktemp("slow")
    config = folder / "cell.toml"
    config.write_text(f"[sim]\njobs_submit_delay_s = {SUBMIT_DELAY_S}\n")
    settings = make_sim_settings(folder / "state")
    with start_cell(settings, folder / "cell-run.log", ["--config", str(config)]) as cell:
        yield cell


def _listed(entries: list[Any], job_id: str) -> int:
    return sum(1 for entry in entries if entry.JobOrder.JobOrderID == job_id)


async def test_a_store_under_a_slow_jobs_service_answers_good_and_the_job_is_there_once(
    slow_cell: RunningCell,
) -> None:
    async with connect(slow_cell) as mes:  # request timeout 4 s: the Store may wait 3 s
        state = mes.client.nodes.server_state
        store = asyncio.ensure_future(mes.store(job_order("SLOW-1")))
        await asyncio.sleep(0.2)  # the Store is with the jobs service
        # The connection goes on meanwhile: a read (what asyncua's watchdog sends) is answered
        # while the Store still waits.
        await state.read_value()
        assert not store.done(), "the Store was answered before the slow jobs service stored it"
        answer = await store
        assert answer.StatusCode.is_good(), answer.StatusCode
        assert return_status(answer) == RS_OK
        await eventually(
            lambda: _once(mes, "SLOW-1"), 5, "SLOW-1 listed in JobOrderList", interval_s=0.05
        )
        await asyncio.sleep(0.5)  # nothing else comes after
        assert _listed(await mes.job_list(), "SLOW-1") == 1
    jobs = slow_cell.client().get("/api/jobs").json()
    assert [job["id"] for job in jobs].count("SLOW-1") == 1


async def _once(mes: Mes, job_id: str) -> bool:
    return _listed(await mes.job_list(), job_id) == 1


async def test_a_store_answered_after_the_clients_timeout_is_refused_and_withdrawn(
    slow_cell: RunningCell,
) -> None:
    async with connect(slow_cell, events=True) as mes:
        request = ua.CallRequest()
        request.Parameters.MethodsToCall = [
            ua.CallMethodRequest(
                ObjectId=mes.control.nodeid,
                MethodId=(await mes.method(mes.control, "Store")).nodeid,
                InputArguments=[ua.Variant(job_order("LATE-1")), comments()],
            )
        ]
        # This Call's TimeoutHint is 1 s: the gateway waits 0.75 s, less than the jobs service.
        data = await mes.client.uaclient.protocol.send_request(request, timeout=1.0)
        response = ua.ua_binary.struct_from_binary(ua.CallResponse, data)
        [answer] = response.Results
        assert answer.StatusCode.name == "Uncertain"
        assert return_status(answer) == RS_UNABLE_TO_ACCEPT, "the spec's bit alone"

        # The jobs service stores it after all; the gateway cancels it as the MES user: the
        # MES sees it come and go (its entry and its removal event) and nothing stays listed.
        def removal_seen() -> bool:
            return any(
                e.JobOrder is not None
                and e.JobOrder.JobOrderID == "LATE-1"
                and "removed" in (e.Message.Text or "")
                for e in mes.events
            )

        await eventually(_async(removal_seen), 15, "the removal of LATE-1", interval_s=0.1)
        assert _listed(await mes.job_list(), "LATE-1") == 0
        # The gateway says why, as the MES user, in the record of the jobs service.
        log = slow_cell.log_path.read_text()
        assert "Store LATE-1 for mes: stored after the MES was told it was not; cancelled" in log
    assert "LATE-1" not in [j["id"] for j in slow_cell.client().get("/api/jobs").json()]


def _async(probe: Any) -> Any:
    async def check() -> Any:
        return probe()

    return check


# -- 1,000 job orders at the field limits ----------------------------------------------------


def _largest_order(job_id: str) -> Any:
    """A job order with every text at its byte limit (ASCII) and every parameter used."""
    limits = JOB_ORDER_LIMITS
    text = limits.parameter_text_max_bytes
    parameters = [
        ua.ISA95ParameterDataType(
            ID="RunsPlanned", Value=ua.Variant(limits.runs_planned_max, ua.VariantType.UInt32)
        ),
        ua.ISA95ParameterDataType(
            ID="JobName",
            Value=ua.Variant(
                [ua.LocalizedText("n" * limits.name_max_bytes)], ua.VariantType.LocalizedText
            ),
        ),
    ]
    for index in range(limits.parameters_max):
        parameter = ua.ISA95ParameterDataType(
            ID=f"p{index:02d}".ljust(text, "k"), Value=ua.Variant("v" * text, ua.VariantType.String)
        )
        parameter.EngineeringUnits = ua.EUInformation(DisplayName=ua.LocalizedText("u" * text))
        parameters.append(parameter)
    return ua.ISA95JobOrderDataType(
        JobOrderID=job_id.ljust(limits.id_max_bytes, "x"),
        WorkMasterID=[ua.ISA95WorkMasterDataType(ID="2")],
        Priority=limits.priority_min,
        EndTime=datetime.now(UTC) + timedelta(days=2),
        JobOrderParameters=parameters,
    )


async def _store_many(mes: Mes, prefix: str, count: int) -> None:
    for index in range(count):
        answer = await mes.store(_largest_order(f"{prefix}-{index:04d}-"))
        assert return_status(answer) == RS_OK, f"{prefix}-{index}: {return_status(answer):#x}"


@pytest.fixture(scope="module")
def full_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """A cell with JobOrderLimits.job_orders_max job orders at the field limits."""
    folder = tmp_path_factory.mktemp("full")
    with start_cell(make_sim_settings(folder / "state"), folder / "cell-run.log") as cell:
        started = time.monotonic()
        asyncio.run(_fill(cell))
        took = time.monotonic() - started
        print(f"stored {JOB_ORDER_LIMITS.job_orders_max} jobs in {took:.1f} s")
        yield cell


async def _fill(cell: RunningCell) -> None:
    # Four MES connections, each storing a quarter: a connection's Calls run one after another.
    lanes = 4
    share = JOB_ORDER_LIMITS.job_orders_max // lanes

    async def lane(number: int) -> None:
        # Generous timeouts: the fill is not what is measured, and on two shared cores a
        # Store may be slow; the gateway waits up to the request timeout less a margin.
        async with connect(cell, timeout_s=30, watchdog_s=30) as mes:
            await _store_many(mes, f"L{number}", share)

    async with connect(cell):  # makes the test client's certificate once, before the lanes
        pass
    await asyncio.gather(*(lane(n) for n in range(lanes)))
    # Every Store was answered Good; JobOrderList follows the jobs service's feed, a moment
    # behind the last answers (981 of 1000 listed once, read right after the fill).
    async with connect(cell, timeout_s=30, watchdog_s=30) as mes:
        deadline = time.monotonic() + 60
        while len(await mes.job_list()) < JOB_ORDER_LIMITS.job_orders_max:
            assert time.monotonic() < deadline, "JobOrderList never listed every stored job"
            await asyncio.sleep(1.0)


async def _list_node_ids(cell: RunningCell) -> tuple[str, str]:
    async with connect(cell) as mes:
        order_list = await mes.control.get_child(mes.isa("JobOrderList"))
        responses = await mes.results.get_child(mes.isa("JobOrderResponseList"))
        return order_list.nodeid.to_string(), responses.nodeid.to_string()


async def test_a_full_job_order_list_reads_whole_with_asyncuas_default_client(
    full_cell: RunningCell,
) -> None:
    order_list, responses = await _list_node_ids(full_cell)
    client = Client(f"opc.tcp://127.0.0.1:{full_cell.settings.opcua_port}/")  # its defaults
    await client.connect()
    try:
        started = time.monotonic()
        # Both lists in one Read, as a client polling them would ask: the largest answer.
        [listed, answered] = await client.uaclient.read(
            ua.ReadParameters(
                NodesToRead=[
                    ua.ReadValueId(NodeId=ua.NodeId.from_string(node), AttributeId=13)
                    for node in (order_list, responses)
                ]
            )
        )
        took = time.monotonic() - started
        assert listed.StatusCode.is_good() and answered.StatusCode.is_good()
        assert len(listed.Value.Value) == JOB_ORDER_LIMITS.job_orders_max
        size = len(ua.ua_binary.variant_to_binary(listed.Value))
        print(f"JobOrderList: {JOB_ORDER_LIMITS.job_orders_max} entries, {size / 2**20:.1f} MiB")
        print(f"both lists read in {took:.1f} s")
    finally:
        # asyncua's own 1 s watchdog may have given up on the connection meanwhile: a read of
        # many MiB takes longer on two shared cores. That is the client's probe, not the read.
        with contextlib.suppress(Exception):
            await client.disconnect()


async def test_a_full_job_order_list_reads_whole_with_node_opcuas_default_client(
    full_cell: RunningCell,
) -> None:
    node = shutil.which("node")
    if node is None or not NODE_CLIENT.is_dir():
        pytest.fail("node and share/node-opcua are needed: run `make setup`")
    order_list, responses = await _list_node_ids(full_cell)
    endpoint = f"opc.tcp://127.0.0.1:{full_cell.settings.opcua_port}/"
    done = await asyncio.to_thread(
        subprocess.run,
        [node, str(NODE_SCRIPT), endpoint, order_list, responses],
        capture_output=True,
        text=True,
        timeout=120,
        env={
            **os.environ,
            "NODE_PATH": str(NODE_CLIENT),
            "HOME": str(Path(full_cell.settings.state_dir).parent),  # its PKI folder goes here
            "OPCUA_USER": "viewer",
            "OPCUA_PASSWORD": "viewer-sim",
        },
        check=False,
    )
    lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-2000:])
    by_node = {line["nodeId"]: line for line in lines}
    assert by_node[order_list]["status"] == "Good", by_node
    assert by_node[order_list]["count"] == JOB_ORDER_LIMITS.job_orders_max, by_node
    assert by_node[responses]["status"] == "Good", by_node


async def test_the_advertised_limits_carry_the_largest_lists() -> None:
    """Message size and chunk count agree, and hold both lists at the maximum count."""
    from asyncua.common.connection import MessageChunk

    from cell import Settings
    from gateways.mes._server import load_model
    from gateways.mes._transport import transport_limits

    model = await load_model(Settings(sim=True), ROOT / "share" / "nodesets")
    sizing = transport_limits(model.nodes.ns.isa95)
    limits = sizing.limits
    assert limits.max_message_size >= sizing.job_order_list_bytes + sizing.response_list_bytes
    body_per_chunk = MessageChunk.max_body_size(_Sized(), limits.max_send_buffer)
    assert limits.max_chunk_count * body_per_chunk >= limits.max_message_size
    print(f"advertised {limits.max_message_size >> 20} MiB in {limits.max_chunk_count} chunks")


class _Sized:
    """The largest per-chunk cost of the policies offered: AES blocks, a SHA-256 HMAC."""

    def encrypted_block_size(self) -> int:
        return 16

    def plain_block_size(self) -> int:
        return 16

    def signature_size(self) -> int:
        return 32

    def min_padding_size(self) -> int:
        return 1
