"""The OPC UA transport limits of the MES server, sized so the job order lists always fit.

A client reads JobOrderList whole in one Read: clients bound a response by what the server
advertises in its Acknowledge (asyncua's client and node-opcua's take the server's
MaxMessageSize and MaxChunkCount when their own are 0, their default), so the server must
advertise room for the largest list it can hold: `JobOrderLimits.job_orders_max` job orders,
every text field at its limit (the limits count UTF-8 bytes, so all-ASCII text at the limit is
the largest), plus JobOrderResponseList in the same Read. `transport_limits` encodes such a
worst-case job with the model's own structures, multiplies, adds room for the response around it,
and derives a chunk count that carries that many bytes in chunks of `CHUNK_BYTES`: message size
and chunk count consistent. With the default limits that is 19 MiB in 308 chunks of 64 KiB.

asyncua applies one set of limits both ways; `ServerTransportLimits` keeps the advertised ones
for what the server sends and bounds what it receives at `REQUEST_BYTES` (a request is far
smaller: one job order is about 17 KiB), so a connection that is not yet a session can make the
server buffer 2 MiB, not 19: with the connection pools (gateways/mes/_slots.py) that bounds what
unauthenticated peers can hold in memory at about 400 MiB rather than 3.6 GiB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from asyncua.common.connection import TransportLimits
from asyncua.ua.ua_binary import extensionobject_to_binary

from cell import (
    JOB_ORDER_LIMITS,
    JobOrder,
    JobOrderLimits,
    JobParameter,
    JobResult,
    JobState,
    JobStatus,
    JobSubstate,
)
from gateways.mes import _isa95 as isa95

# The largest chunk either side sends (asyncua's default; node-opcua asks for more, and the
# Acknowledge settles on the smaller).
CHUNK_BYTES = 65535
# What a chunk spends on headers, sequence header, signature and padding, at most (about 100
# bytes with Aes256_Sha256_RsaPss; generous so the chunk count never falls short).
_CHUNK_OVERHEAD_BYTES = 512
# Room for the Read response around the lists (headers, DataValues, diagnostics) and for a
# Variant's own bytes; a MiB rounds it up.
_HEADROOM_BYTES = 1024 * 1024
_MIB = 1024 * 1024
# The largest request the server buffers (a megabyte of hostile text still reaches the checks,
# which refuse it with a clear answer); in chunks of CHUNK_BYTES.
REQUEST_BYTES = 2 * _MIB
REQUEST_CHUNKS = math.ceil(REQUEST_BYTES / (CHUNK_BYTES - _CHUNK_OVERHEAD_BYTES)) + 1


@dataclass
class ServerTransportLimits(TransportLimits):  # type: ignore[misc]  # asyncua is untyped
    """asyncua's limits, with what the server receives bounded apart from what it sends.

    asyncua checks `is_msg_size_within_limit` and `is_chunk_count_within_limit` only on what it
    receives (asyncua/common/connection.py `_receive`), against the negotiated maxima, which
    are sized for the largest response; these bound a request at `REQUEST_BYTES` instead.
    Refused the way asyncua refuses any oversized message: BadRequestTooLarge.
    """

    max_request_bytes: int = REQUEST_BYTES
    max_request_chunks: int = REQUEST_CHUNKS

    def is_msg_size_within_limit(self, sz: int) -> bool:
        return sz <= self.max_request_bytes and super().is_msg_size_within_limit(sz)

    def is_chunk_count_within_limit(self, sz: int) -> bool:
        return sz <= self.max_request_chunks and super().is_chunk_count_within_limit(sz)


@dataclass(frozen=True, slots=True)
class TransportSizing:
    """The advertised limits and the largest lists they were sized for."""

    limits: TransportLimits
    job_order_list_bytes: int
    response_list_bytes: int


def _worst_case_job(limits: JobOrderLimits) -> JobStatus:
    """A job with every text at its byte limit (ASCII) and every list full."""
    text = limits.parameter_text_max_bytes
    parameters = tuple(
        JobParameter(f"{index:04d}".ljust(text, "k"), "v" * text, "u" * text)
        for index in range(limits.parameters_max)
    )
    order = JobOrder(
        job_order_id="J" * limits.id_max_bytes,
        program=0xFFFF,
        runs_planned=limits.runs_planned_max,
        priority=limits.priority_min,
        start_time_ns=1_700_000_000_000_000_000,
        end_time_ns=1_800_000_000_000_000_000,
        name="n" * limits.name_max_bytes,
        parameters=parameters,
    )
    return JobStatus(
        order=order,
        state=JobState.INTERRUPTED,
        substate=JobSubstate.SUSPENDED,
        runs_completed=0xFFFF_FFFF,
        parts_good=0xFFFF_FFFF,
        parts_bad=0xFFFF_FFFF,
        result=JobResult.UNSUCCESSFUL,
        started_at_ns=1_700_000_000_000_000_000,
        ended_at_ns=1_800_000_000_000_000_000,
    )


def _encoded_bytes(value: object) -> int:
    return len(extensionobject_to_binary(value))


def transport_limits(isa95_ns: int, limits: JobOrderLimits = JOB_ORDER_LIMITS) -> TransportSizing:
    """The server's transport limits for job order lists of `limits` (needs the model loaded:
    the ISA-95 structures are asyncua's, generated from the NodeSets)."""
    job = _worst_case_job(limits)
    entry = _encoded_bytes(isa95.job_to_isa95(job, isa95_ns))
    response = _encoded_bytes(isa95.response_to_isa95(job, isa95_ns))
    count = limits.job_orders_max
    job_order_list = count * entry
    response_list = count * response
    message = math.ceil((job_order_list + response_list + _HEADROOM_BYTES) / _MIB) * _MIB
    chunks = math.ceil(message / (CHUNK_BYTES - _CHUNK_OVERHEAD_BYTES)) + 1
    return TransportSizing(
        limits=ServerTransportLimits(
            max_recv_buffer=CHUNK_BYTES,
            max_send_buffer=CHUNK_BYTES,
            max_chunk_count=chunks,
            max_message_size=message,
        ),
        job_order_list_bytes=job_order_list,
        response_list_bytes=response_list,
    )
