"""Glue between the register image and pymodbus: a `ModbusTcpServer` over `SimDevice(action=...)`.

The image here is the one source of truth. The action hook checks each client request against the
register map, records supervisor writes, and copies the image into pymodbus's live register list
before the request is served, so a client always reads what the last scan published.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from mockplc._cell import SupervisorRequests
from mockplc._registers import (
    REGISTER_COUNT,
    STATUS_BLOCK_END,
    UNIT_ID,
    WRITABLE_ADDRESSES,
    Reg,
)

# Coil and discrete-input functions: the map has holding registers only.
_BIT_FUNCTIONS = frozenset({1, 2, 5, 15})


class ModbusFace:
    """The register image as Modbus clients see it, with the map's write rules enforced."""

    def __init__(self, exception_code: Callable[[], int]) -> None:
        self._image = [0] * REGISTER_COUNT
        self._image[Reg.SPEED_OVERRIDE_PCT] = 100
        self._exception_code = exception_code
        self._command_in_seq_write = True
        self._program_in_seq_write = True
        self.requests_served = 0
        self.writes_refused = 0
        self.exceptions_injected = 0

    def snapshot(self) -> tuple[int, ...]:
        """The whole register image, 0..REGISTER_COUNT-1."""
        return tuple(self._image)

    def supervisor_requests(self) -> SupervisorRequests:
        """The request block as the scan reads it, after every write so far has landed."""
        image = self._image
        return SupervisorRequests(
            heartbeat=image[Reg.SUP_HEARTBEAT],
            program=image[Reg.PROG_REQ],
            command=image[Reg.CMD],
            command_seq=image[Reg.CMD_SEQ],
            speed_override_pct=image[Reg.SPEED_OVERRIDE_PCT],
            command_in_seq_write=self._command_in_seq_write,
            program_in_seq_write=self._program_in_seq_write,
        )

    def publish(self, status: Sequence[int], speed_override_pct: int) -> None:
        """Install one scan's status block and the clamped speed override."""
        self._image[:STATUS_BLOCK_END] = status
        self._image[Reg.SPEED_OVERRIDE_PCT] = speed_override_pct

    def write_registers(self, writes: Sequence[tuple[int, int]]) -> bool:
        """Apply one client write request (address, value pairs) whole, or refuse it whole.

        The one write hook of every client face (Modbus and OPC UA): a request touching any
        address outside 100..104 writes nothing. CMD and PROG_REQ count as part of a CMD_SEQ
        change only when they arrive in the same request, as the handshake requires.
        """
        written = {address for address, _ in writes}
        if not writes or not written <= WRITABLE_ADDRESSES:
            self.writes_refused += 1
            return False
        for address, value in writes:
            self._image[address] = value
        if Reg.CMD_SEQ in written:
            self._command_in_seq_write = Reg.CMD in written
            self._program_in_seq_write = Reg.PROG_REQ in written
        return True

    async def on_request(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """pymodbus action hook: runs before every request of unit 1 is served."""
        self.requests_served += 1
        if code := self._exception_code():
            self.exceptions_injected += 1
            return ExcCodes(code)
        if function_code in _BIT_FUNCTIONS:
            return ExcCodes.ILLEGAL_FUNCTION
        if set_values is not None:
            writes = [(address + offset, int(v)) for offset, v in enumerate(set_values)]
            if not self.write_registers(writes):
                return ExcCodes.ILLEGAL_ADDRESS
        # pymodbus then serves (or writes into) this list; start_address is 0 for our block.
        registers[start_address : start_address + REGISTER_COUNT] = self._image
        return None


async def _unknown_unit(
    function_code: int,
    start_address: int,
    address: int,
    count: int,
    registers: list[int],
    set_values: list[int] | list[bool] | None,
) -> ExcCodes | None:
    """Answer other unit ids as a gateway with no such device would."""
    return ExcCodes.GATEWAY_NO_RESPONSE


def build_modbus_server(face: ModbusFace, host: str, port: int) -> ModbusTcpServer:
    """A pymodbus TCP server for the face on unit 1, other units answered with 0x0B."""
    cell_plc = SimDevice(
        id=UNIT_ID,
        simdata=[SimData(0, count=REGISTER_COUNT, values=0, datatype=DataType.REGISTERS)],
        action=face.on_request,
    )
    # Device id 0 catches every unit id not defined elsewhere.
    other_units = SimDevice(
        id=0,
        simdata=[SimData(0, count=REGISTER_COUNT, values=0, datatype=DataType.REGISTERS)],
        action=_unknown_unit,
    )
    return ModbusTcpServer([cell_plc, other_units], address=(host, port))


def bound_port(server: ModbusTcpServer) -> int:
    """The TCP port a listening pymodbus server is bound to."""
    listener = server.transport
    if not isinstance(listener, asyncio.Server):
        raise RuntimeError("the Modbus server is not listening")
    port: int = listener.sockets[0].getsockname()[1]
    return port
