"""Hostile and valid-shaped OPC UA arguments for the MES method fuzzer, from a seeded `Random`.

Every generator takes the argument as the method node declares it (DataType, ValueRank) and a
`random.Random`, so a run repeats exactly for one seed. Strings that must reach the server as
bytes that are not UTF-8 (asyncua's String is a `str`) are sent as a placeholder `str` of the
same encoded length, swapped for the raw bytes in the encoded request just before it is sent
(`raw_strings`), so every length prefix around them stays right.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import random
import struct
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from asyncua import ua
from asyncua.client import ua_client
from asyncua.ua.ua_binary import struct_to_binary

# Job order ids the valid-shaped calls draw from: few, so Store meets a duplicate, Start a job
# that exists, Cancel one that was stored, and so on down into the jobs service.
JOB_IDS = ("FZ-1", "FZ-2", "FZ-3", "FZ-4")
# The biggest string sent, far below the server's 4 MiB message limit (CELL_FUZZ_HUGE_BYTES
# changes it, to look past the freeze a long log line causes while that is not fixed).
HUGE_STRING_BYTES = int(os.environ.get("CELL_FUZZ_HUGE_BYTES", str(1024 * 1024)))
# Program ids, good and bad: Arabic-Indic and full-width digits, zero, too long, not a number.
PROGRAM_IDS = ("1", "2", "2", "3", "6", "0", "7", "99999", "-1", "\u0663", "\uff13", "x", "")
_MARK = "\U0010fffd"  # a noncharacter: never in a value a generator makes otherwise

# Bytes that are not UTF-8: a lone continuation byte, an overlong NUL, a UTF-16 surrogate, a
# code point above U+10FFFF, a sequence cut short, bytes UTF-8 never uses.
INVALID_UTF8 = (
    b"\x80",
    b"\xc0\x80",
    b"\xed\xa0\x80",
    b"\xf4\x90\x80\x80",
    b"\xe2\x82",
    b"\xff\xfe",
    b"\xc3",
)


class RawStrings:
    """Placeholders for raw string bytes, swapped in the encoded request before it is sent."""

    def __init__(self) -> None:
        self._swaps: dict[bytes, bytes] = {}

    def string(self, data: bytes) -> str:
        """A `str` whose UTF-8 encoding is as long as `data`, sent as `data` itself."""
        number = len(self._swaps)
        head = f"{_MARK}{number:06d}"
        width = len(head.encode())
        if len(data) < width + 1:
            data = data.ljust(width + 1, b"x")
        placeholder = head + "x" * (len(data) - width)
        self._swaps[placeholder.encode()] = data
        return placeholder

    def swap(self, binary: bytes) -> bytes:
        """The encoded request with every placeholder replaced by its raw bytes."""
        if _MARK.encode() not in binary:
            return binary
        for placeholder, data in self._swaps.items():
            binary = binary.replace(placeholder, data)
        return binary


@contextlib.contextmanager
def raw_strings() -> Iterator[RawStrings]:
    """Swap raw-string placeholders in every request asyncua's client encodes meanwhile."""
    raw = RawStrings()
    original = ua_client.struct_to_binary

    def encode(obj: Any) -> bytes:
        return raw.swap(original(obj))

    ua_client.struct_to_binary = encode
    try:
        yield raw
    finally:
        ua_client.struct_to_binary = original


@dataclass(frozen=True, slots=True)
class Argument:
    """One input argument as the method node declares it."""

    name: str
    data_type: ua.NodeId
    value_rank: int


@dataclass(frozen=True, slots=True)
class FuzzValue:
    """A value to send and what it is, for the report."""

    variant: ua.Variant
    label: str
    # A JobOrder whose encoding is broken (cut, padded, random, lying): never to be accepted.
    malformed: bool = False


class ValueMaker:
    """Makes argument values for one method's calls from one seeded `Random`."""

    def __init__(self, rng: random.Random, raw: RawStrings) -> None:
        self.rng = rng
        self.raw = raw

    # -- strings ------------------------------------------------------------------------------

    def invalid_utf8(self) -> str:
        """A string that reaches the server as bytes that are not UTF-8."""
        bad = self.rng.choice(INVALID_UTF8)
        return self.raw.string(b"FZ-" + bad + b"-" + bad)

    def hostile_text(self) -> tuple[str, str]:
        """A string meant to break something, and its label."""
        rng = self.rng
        choice = rng.randrange(9)
        if choice == 0:
            return "", "empty"
        if choice == 1:
            size = rng.choice(
                (
                    min(65_537, HUGE_STRING_BYTES),
                    min(256 * 1024, HUGE_STRING_BYTES),
                    HUGE_STRING_BYTES,
                )
            )
            return "J" * size, f"{size} chars"
        if choice == 2:
            return self.invalid_utf8(), "invalid UTF-8"
        if choice == 3:
            return "FZ-\x00-\x1b[31m-\r\n", "NUL and control characters"
        if choice == 4:
            return "FZ-\u202e1-\u200b", "bidi override and zero width"
        if choice == 5:
            return "FZ-e\u0301", "decomposed accent"
        if choice == 6:
            return "FZ-\u0410", "Cyrillic look-alike"
        if choice == 7:
            return "%s%n{0}${jndi:x}'; --", "format and injection strings"
        return "".join(chr(rng.randrange(0x20, 0xD7FF)) for _ in range(40)), "random unicode"

    def job_id(self) -> tuple[str, str]:
        """A job order id: mostly one of the pool, sometimes hostile."""
        if self.rng.random() < 0.7:
            job_id = self.rng.choice(JOB_IDS)
            return job_id, f"id {job_id}"
        return self.hostile_text()

    # -- structures ---------------------------------------------------------------------------

    def comments(self) -> ua.Variant:
        """A Comment argument (LocalizedText[]), sometimes odd."""
        rng = self.rng
        choice = rng.randrange(5)
        if choice == 0:
            return ua.Variant([], ua.VariantType.LocalizedText)
        if choice == 1:
            return ua.Variant(None, ua.VariantType.LocalizedText, is_array=True)
        texts = [ua.LocalizedText("from the fuzzer", "en")]
        if choice == 2:
            texts = [ua.LocalizedText(self.hostile_text()[0], self.invalid_utf8())]
        if choice == 3:
            texts = [ua.LocalizedText(None, None) for _ in range(rng.randrange(1, 20))]
        return ua.Variant(texts, ua.VariantType.LocalizedText)

    def _runs(self) -> ua.Variant:
        rng = self.rng
        kind = rng.choice(
            (
                ua.VariantType.UInt32,
                ua.VariantType.UInt32,
                ua.VariantType.Int64,
                ua.VariantType.Byte,
                ua.VariantType.Double,
                ua.VariantType.String,
                ua.VariantType.Boolean,
                ua.VariantType.Null,
            )
        )
        values: dict[ua.VariantType, Any] = {
            ua.VariantType.UInt32: rng.choice((0, 1, 2, 3, 1000, 0xFFFF_FFFF)),
            ua.VariantType.Int64: rng.choice((-1, -(2**63), 2**63 - 1, 2**32)),
            ua.VariantType.Byte: rng.choice((0, 1, 255)),
            ua.VariantType.Double: rng.choice((2.0, float("nan"), float("inf"), -0.0)),
            ua.VariantType.String: "2",
            ua.VariantType.Boolean: True,
            ua.VariantType.Null: None,
        }
        return ua.Variant(values[kind], kind)

    def job_order(self) -> tuple[Any, str]:
        """An ISA95JobOrderDataType: valid-shaped, with one field or another bent."""
        rng = self.rng
        job_id, label = self.job_id()
        if rng.random() < 0.4:
            # Clean: a program the mock has and a few runs, so the jobs service stores it.
            clean = ua.ISA95JobOrderDataType(
                JobOrderID=rng.choice(JOB_IDS),
                WorkMasterID=[ua.ISA95WorkMasterDataType(ID=rng.choice(("1", "2", "3")))],
                JobOrderParameters=[
                    ua.ISA95ParameterDataType(
                        ID="RunsPlanned",
                        Value=ua.Variant(rng.randrange(1, 4), ua.VariantType.UInt32),
                    )
                ],
            )
            return clean, f"clean JobOrder {clean.JobOrderID}"
        program = rng.choice(PROGRAM_IDS)
        masters = [ua.ISA95WorkMasterDataType(ID=program)]
        if rng.random() < 0.1:
            masters = rng.choice(([], masters * 2, [ua.ISA95WorkMasterDataType(ID=None)]))
        parameters = [ua.ISA95ParameterDataType(ID="RunsPlanned", Value=self._runs())]
        extra = rng.randrange(6)
        if extra == 1:
            parameters.append(parameters[0])
        elif extra == 2:
            name = ua.Variant(
                [ua.LocalizedText(self.hostile_text()[0])], ua.VariantType.LocalizedText
            )
            parameters.append(ua.ISA95ParameterDataType(ID="JobName", Value=name))
        elif extra == 3:
            parameters.append(
                ua.ISA95ParameterDataType(
                    ID=self.hostile_text()[0], Value=ua.Variant(self.invalid_utf8())
                )
            )
        elif extra == 4:
            parameters = [
                ua.ISA95ParameterDataType(ID=f"P{n}", Value=ua.Variant(n, ua.VariantType.Int32))
                for n in range(rng.randrange(1, 200))
            ]
        elif extra == 5:
            parameters.append(ua.ISA95ParameterDataType(ID=None, Value=ua.Variant()))
        times = (
            None,
            datetime.datetime(1601, 1, 1),
            datetime.datetime(9999, 12, 31, 23, 59, 59),
            datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC),
        )
        order = ua.ISA95JobOrderDataType(
            JobOrderID=job_id,
            WorkMasterID=masters,
            JobOrderParameters=parameters,
            Priority=rng.choice((0, 1, -32768, 32767)),
            StartTime=rng.choice(times),
            EndTime=rng.choice(times),
            Description=rng.choice(
                (None, [], [ua.LocalizedText(self.hostile_text()[0])], [ua.LocalizedText("job")])
            ),
        )
        return order, f"JobOrder {label}, program {program!r}, extra {extra}"

    def job_order_object(self) -> tuple[ua.ExtensionObject, str]:
        """A JobOrder as an ExtensionObject whose body is random, missing, cut or padded."""
        rng = self.rng
        order, _ = self.job_order()
        type_id = ua.typeid_by_extension_objects[type(order)]
        body = struct_to_binary(order)
        choice = rng.randrange(6)
        if choice == 0:
            return ua.ExtensionObject(TypeId=type_id), "JobOrder without a body"
        if choice == 1:
            cut = rng.randrange(0, len(body))
            return ua.ExtensionObject(TypeId=type_id, Body=body[:cut]), f"JobOrder cut at {cut}"
        if choice == 2:
            extra = rng.randbytes(rng.randrange(1, 64))
            return ua.ExtensionObject(TypeId=type_id, Body=body + extra), "JobOrder + trailing"
        if choice == 3:
            size = rng.randrange(0, 512)
            return ua.ExtensionObject(TypeId=type_id, Body=rng.randbytes(size)), "random body"
        if choice == 4:
            # A length prefix that claims far more than there is.
            lying = struct.pack("<i", 0x7FFF_FFF0) + body[4:]
            return ua.ExtensionObject(TypeId=type_id, Body=lying), "JobOrder lying length"
        unknown = ua.NodeId(rng.randrange(1, 1 << 30), rng.randrange(0, 6))
        return ua.ExtensionObject(TypeId=unknown, Body=body), "unknown type id"

    def states(self) -> tuple[list[Any], str]:
        """An ISA95StateDataType[] filter, valid-shaped or not."""
        rng = self.rng
        entries = []
        for _ in range(rng.randrange(0, 8)):
            path = ua.RelativePath()
            if rng.random() < 0.3:
                path = ua.RelativePath(
                    Elements=[
                        ua.RelativePathElement(
                            TargetName=ua.QualifiedName(self.hostile_text()[0], rng.randrange(9))
                        )
                    ]
                )
            entries.append(
                ua.ISA95StateDataType(
                    BrowsePath=path,
                    StateText=ua.LocalizedText(rng.choice(("Running", "", "Ended"))),
                    StateNumber=rng.choice((1, 2, 3, 4, 5, 6, 0, 7, 2**31, 2**32 - 1)),
                )
            )
        return entries, f"{len(entries)} states"

    # -- any value ----------------------------------------------------------------------------

    def hostile(self) -> FuzzValue:
        """A value of any type: wrong types, NULL, arrays, extremes, odd structures."""
        rng = self.rng
        vt = ua.VariantType
        makers: list[Callable[[], FuzzValue]] = [
            lambda: FuzzValue(ua.Variant(), "Null"),
            lambda: FuzzValue(ua.Variant(rng.choice((True, False)), vt.Boolean), "Boolean"),
            lambda: FuzzValue(ua.Variant(rng.choice((-128, 127)), vt.SByte), "SByte"),
            lambda: FuzzValue(ua.Variant(rng.choice((0, 2**32 - 1)), vt.UInt32), "UInt32"),
            lambda: FuzzValue(
                ua.Variant(rng.choice((-(2**63), 2**63 - 1)), vt.Int64), "Int64 extreme"
            ),
            lambda: FuzzValue(ua.Variant(2**64 - 1, vt.UInt64), "UInt64 max"),
            lambda: FuzzValue(
                ua.Variant(rng.choice((float("nan"), float("-inf"), 1e308, -0.0)), vt.Double),
                "Double extreme",
            ),
            lambda: FuzzValue(ua.Variant(3.4e38, vt.Float), "Float max"),
            lambda: FuzzValue(ua.Variant(self.hostile_text()[0], vt.String), "String"),
            lambda: FuzzValue(ua.Variant(None, vt.String), "null String"),
            lambda: FuzzValue(
                ua.Variant(rng.randbytes(rng.randrange(0, 300)), vt.ByteString), "ByteString"
            ),
            lambda: FuzzValue(ua.Variant(b"FZ-1", vt.ByteString), "ByteString of an id"),
            lambda: FuzzValue(
                ua.Variant(
                    rng.choice((datetime.datetime(1601, 1, 1), datetime.datetime(9999, 12, 31))),
                    vt.DateTime,
                ),
                "DateTime extreme",
            ),
            lambda: FuzzValue(ua.Variant(uuid.UUID(int=rng.getrandbits(128)), vt.Guid), "Guid"),
            lambda: FuzzValue(ua.Variant(ua.NodeId("FZ-1", 1), vt.NodeId), "NodeId"),
            lambda: FuzzValue(ua.Variant(ua.QualifiedName("FZ-1", 3), vt.QualifiedName), "QName"),
            lambda: FuzzValue(ua.Variant(ua.LocalizedText("FZ-1"), vt.LocalizedText), "LText"),
            lambda: FuzzValue(
                ua.Variant(ua.StatusCode(ua.StatusCodes.BadUnexpectedError), vt.StatusCode),
                "StatusCode",
            ),
            lambda: FuzzValue(ua.Variant(["FZ-1", "FZ-2"], vt.String), "String[]"),
            lambda: FuzzValue(ua.Variant([], vt.String), "empty String[]"),
            lambda: FuzzValue(ua.Variant(list(range(rng.randrange(0, 1000))), vt.Int32), "Int32[]"),
            lambda: FuzzValue(
                ua.Variant([[1, 2], [3, 4]], vt.Int32, Dimensions=[2, 2]), "Int32[2,2]"
            ),
            lambda: FuzzValue(
                ua.Variant(ua.Variant(1, vt.Int32), vt.Variant), "Variant in Variant"
            ),
            lambda: FuzzValue(
                ua.Variant(ua.Argument(Name="FZ"), vt.ExtensionObject), "another structure"
            ),
            lambda: FuzzValue(
                ua.Variant(ua.ExtensionObject(), vt.ExtensionObject), "empty ExtensionObject"
            ),
            lambda: FuzzValue(
                ua.Variant(self.job_order_object()[0], vt.ExtensionObject),
                "bent JobOrder object",
                malformed=True,
            ),
        ]
        return rng.choice(makers)()

    def valid_shaped(self, argument: Argument) -> FuzzValue:
        """A value of the declared type, with contents bent toward the edges."""
        vt = ua.VariantType
        name = argument.name
        if name == "JobOrder":
            if self.rng.random() < 0.3:
                value, label = self.job_order_object()
                return FuzzValue(ua.Variant(value, vt.ExtensionObject), label, malformed=True)
            order, label = self.job_order()
            return FuzzValue(ua.Variant(order, vt.ExtensionObject), label)
        if name == "JobOrderID":
            text, label = self.job_id()
            return FuzzValue(ua.Variant(text, vt.String), label)
        if name == "Comment":
            return FuzzValue(self.comments(), "comments")
        if name == "JobOrderState":
            entries, label = self.states()
            return FuzzValue(ua.Variant(entries, vt.ExtensionObject), label)
        if name == "EventId":
            return FuzzValue(ua.Variant(self.rng.randbytes(16), vt.ByteString), "EventId")
        if argument.value_rank >= 1:
            return FuzzValue(ua.Variant([], vt.Variant), "empty array")
        return self.hostile()
