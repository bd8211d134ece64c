"""Canonical input over OPC UA, against a real `cell run --sim`, sent as a real client would.

One id, one job: JobOrderID is taken in NFC and must not mix scripts (look-alikes); a program
is named by ASCII digits without leading zeros, as WorkMaster lists them. What does not decode
is a decoding error, not a permission problem: invalid UTF-8 is BadInvalidArgument, a truncated
JobOrder or one with trailing bytes BadDecodingError (the ExtensionObject body built by hand).
Every refusal is one log line naming the user and the method.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from asyncua import ua
from asyncua.ua.ua_binary import struct_to_binary

from tests.conftest import RunningCell
from tests.gateways.mes.mes_support import (
    RS_INVALID_REQUEST,
    RS_OK,
    Mes,
    comments,
    connect,
    job_order,
    return_status,
)

pytestmark = pytest.mark.timeout(120)


def _ids(entries: list[Any]) -> list[str]:
    return [entry.JobOrder.JobOrderID for entry in entries]


def _log_messages(cell: RunningCell) -> list[str]:
    """The messages of the cell's log lines (JSON lines, non-ASCII escaped)."""
    messages: list[str] = []
    for line in cell.log_path.read_text().splitlines():
        if line.startswith("{"):
            try:
                messages.append(str(json.loads(line).get("msg", "")))
            except ValueError:
                continue
    return messages


async def test_an_id_sent_decomposed_names_the_same_job_as_its_composed_form(
    shared_cell: RunningCell,
) -> None:
    composed, decomposed = "CAN-\u00e9", "CAN-e\u0301"  # "CAN-é" in NFC and in NFD
    async with connect(shared_cell) as mes:
        assert return_status(await mes.store(job_order(decomposed))) == RS_OK
        again = await mes.store(job_order(composed))
        assert again.StatusCode.name == "Uncertain", "the same id twice is one job, not two"
        listed = _ids(await mes.job_list())
        assert listed.count(composed) == 1 and decomposed not in listed
        # Either spelling reaches it.
        assert return_status(await mes.control_call("Cancel", decomposed)) == RS_OK
        assert composed not in _ids(await mes.job_list())


@pytest.mark.parametrize(
    "job_id",
    [
        "CAN-\u041c1",  # Latin with a Cyrillic capital em
        "CAN-\u039c2",  # Latin with a Greek capital mu
        "CAN-\u0663",  # Latin with an Arabic-Indic three
    ],
)
async def test_an_id_mixing_look_alike_scripts_is_an_invalid_request(
    shared_cell: RunningCell, job_id: str
) -> None:
    async with connect(shared_cell) as mes:
        answer = await mes.store(job_order(job_id))
        assert answer.StatusCode.name == "Uncertain"
        assert return_status(answer) == RS_INVALID_REQUEST
        assert job_id not in _ids(await mes.job_list())
    wanted = f"Store refused for mes: JobOrderID {job_id!r} mixes scripts"
    assert any(m.startswith(wanted) for m in _log_messages(shared_cell))


async def test_an_id_in_one_other_script_is_a_job(shared_cell: RunningCell) -> None:
    async with connect(shared_cell) as mes:
        for job_id in ("\u0417\u0410\u041a\u0410\u0417-1", "注文ジョブ-1"):  # Russian, Japanese
            assert return_status(await mes.store(job_order(job_id))) == RS_OK, job_id
            assert job_id in _ids(await mes.job_list())
            assert return_status(await mes.control_call("Cancel", job_id)) == RS_OK


@pytest.mark.parametrize("program", ["\u0663", "\uff13", "00002", "02", "0", " 2"])
async def test_a_program_is_named_by_ascii_digits_without_leading_zeros(
    shared_cell: RunningCell, program: str
) -> None:
    job_id = f"CAN-P{ord(program[0]):X}-{len(program)}"
    async with connect(shared_cell) as mes:
        answer = await mes.store(job_order(job_id, program=program))
        assert return_status(answer) == RS_INVALID_REQUEST, "never echoed as another program"
        assert job_id not in _ids(await mes.job_list())


async def test_invalid_utf8_in_an_id_is_bad_invalid_argument(shared_cell: RunningCell) -> None:
    # asyncua writes a lone surrogate as the raw byte it stands for: 0xFF, never valid UTF-8.
    async with connect(shared_cell) as mes:
        answer = await mes.store(job_order("CAN-\udcff"))
        assert answer.StatusCode.name == "BadInvalidArgument"
        assert [r.name for r in answer.InputArgumentResults] == ["BadInvalidArgument", "Good"]
        assert return_status(await mes.store(job_order("CAN-after-utf8"))) == RS_OK
        assert "CAN-after-utf8" in _ids(await mes.job_list())
        assert return_status(await mes.control_call("Cancel", "CAN-after-utf8")) == RS_OK
    messages = _log_messages(shared_cell)
    assert "Store refused for mes: arguments do not fit (BadInvalidArgument)" in messages
    assert "Traceback" not in shared_cell.log_path.read_text()


def _raw_job_order(mes: Mes, body: bytes) -> ua.Variant:
    """A JobOrder argument as bytes on the wire: the ExtensionObject body as given."""
    [type_id] = [
        nid
        for nid, cls in ua.extension_objects_by_typeid.items()
        if cls is ua.ISA95JobOrderDataType
    ]
    return ua.Variant(ua.ExtensionObject(TypeId=type_id, Body=body))


async def _call_raw(mes: Mes, body: bytes) -> ua.CallMethodResult:
    request = ua.CallMethodRequest(
        ObjectId=mes.control.nodeid,
        MethodId=(await mes.method(mes.control, "Store")).nodeid,
        InputArguments=[_raw_job_order(mes, body), comments()],
    )
    result: ua.CallMethodResult = (await mes.client.uaclient.call([request]))[0]
    return result


@pytest.mark.parametrize(
    ("name", "change"),
    [
        ("truncated", lambda body: body[:-7]),
        ("trailing bytes", lambda body: body + b"\xde\xad\xbe\xef"),
        ("garbage", lambda body: b"\xff" * 9),
    ],
)
async def test_a_job_order_that_does_not_decode_is_bad_decoding_error(
    shared_cell: RunningCell, name: str, change: Any
) -> None:
    job_id = f"CAN-RAW-{name.replace(' ', '-')}"
    async with connect(shared_cell) as mes:
        body = struct_to_binary(job_order(job_id))
        assert return_status(await _call_raw(mes, body)) == RS_OK, "the untouched body stores"
        assert return_status(await mes.control_call("Cancel", job_id)) == RS_OK
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await _call_raw(mes, change(body))
        assert refused.value.code == ua.StatusCodes.BadDecodingError, refused.value
        assert job_id not in _ids(await mes.job_list())
        # The session goes on: an encoding bug of the client is not a permission problem.
        assert return_status(await _call_raw(mes, body)) == RS_OK
        assert return_status(await mes.control_call("Cancel", job_id)) == RS_OK
    assert any(
        m.startswith("Call refused for mes (mes) at 127.0.0.1") and "(BadDecodingError)" in m
        for m in _log_messages(shared_cell)
    )


async def test_a_call_the_role_may_not_make_is_logged_with_user_and_method(
    shared_cell: RunningCell,
) -> None:
    async with connect(shared_cell, user="viewer", password="viewer-sim") as viewer:
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await viewer.store(job_order("CAN-VIEWER"))
        assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
    line = next(m for m in _log_messages(shared_cell) if "Call refused for viewer (viewer)" in m)
    assert "may not call Store" in line and "BadUserAccessDenied" in line
