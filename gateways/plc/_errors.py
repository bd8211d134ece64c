"""The PLC gateway's errors. pymodbus and asyncua errors are translated into these in one place
per link (`_link`, `_opcua_link`)."""

from __future__ import annotations

# Classic Modbus exception codes (Modbus Application Protocol v1.1b3, §7).
MODBUS_EXCEPTION_TEXT: dict[int, str] = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}


class PlcError(Exception):
    """Something went wrong talking to the PLC."""


class PlcLinkError(PlcError):
    """The connection to the PLC is lost, refused or not delivering answers."""


class PlcSecurityError(PlcLinkError):
    """The secured link cannot be set up: an untrusted or missing certificate, no secure
    endpoint, or a session the PLC refused. Retrying does not help until someone acts."""


class PlcTimeoutError(PlcLinkError, TimeoutError):
    """The PLC did not answer a request in time."""


class PlcExceptionResponse(PlcError):
    """The PLC answered a request and refused it (a Modbus exception response)."""

    def __init__(self, message: str, *, function_code: int, exception_code: int) -> None:
        super().__init__(message)
        self.function_code = function_code
        self.exception_code = exception_code

    @property
    def exception_text(self) -> str:
        """The exception code in words."""
        return MODBUS_EXCEPTION_TEXT.get(self.exception_code, "unknown exception")

    @property
    def refusal_text(self) -> str:
        """The refusal in words, as command results quote it."""
        return f"Modbus exception {self.exception_code} ({self.exception_text})"


class PlcStatusRefusal(PlcExceptionResponse):
    """The PLC answered an OPC UA request with a Bad status code (no Modbus code: 0)."""

    def __init__(self, message: str, *, status_code: int, status_name: str) -> None:
        super().__init__(message, function_code=0, exception_code=0)
        self.status_code = status_code
        self.status_name = status_name

    @property
    def refusal_text(self) -> str:
        """The refusal in words, as command results quote it."""
        return f"OPC UA status {self.status_name}"


class PlcImageError(PlcError):
    """The PLC answered with a register image of the wrong size or with garbage."""

    def __init__(self, message: str, registers: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.registers = registers
