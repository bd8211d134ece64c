"""A socketcand raw-mode client written from the protocol text alone (plain sockets, no python-can).

linux-can/socketcand doc/protocol.md: `< hi >`, `< open BUS >` → `< ok >`, `< rawmode >` → `< ok >`,
then `< frame ID SECS.USECS DATA >` in, `< send ID LEN B0 B1 ... >` out.
"""

from __future__ import annotations

import re
import socket
import time
from collections import deque
from dataclasses import dataclass

_ELEMENT = re.compile(rb"<[^<>]*>")
_FRAME = re.compile(rb"< frame ([0-9A-F]{3}|[0-9A-F]{8}) (\d+)\.(\d{6}) ([0-9A-F]*) >")


@dataclass(frozen=True)
class Frame:
    """One frame as the server sent it."""

    can_id: int
    time_s: float
    data: bytes
    received_s: float


class RawCanClient:
    """One connection to a socketcand server, in raw mode once `open_raw` has returned."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=5)
        self.buffer = b""
        self.elements: deque[bytes] = deque()

    def close(self) -> None:
        """Close the connection."""
        self.sock.close()

    def __enter__(self) -> RawCanClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def command(self, text: str) -> None:
        """Send one command, `< text >`."""
        self.sock.sendall(f"< {text} >".encode())

    def expect(self, reply: bytes, timeout_s: float = 3.0) -> None:
        """Read the next `< ... >` element; fail unless it is `reply`."""
        element = self.next_element(timeout_s)
        assert element == reply, f"expected {reply!r}, got {element!r}"

    def next_element(self, timeout_s: float = 3.0) -> bytes:
        """The next `< ... >` element the server sent; b"" when the server closed."""
        deadline = time.monotonic() + timeout_s
        while not self.elements:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"nothing from the server within {timeout_s} s")
            self.sock.settimeout(remaining)
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                raise AssertionError(f"nothing from the server within {timeout_s} s") from None
            except ConnectionResetError:
                return b""
            if not chunk:
                return b""
            self.buffer += chunk
            complete = self.buffer.rfind(b">") + 1
            whole, self.buffer = self.buffer[:complete], self.buffer[complete:]
            self.elements.extend(_ELEMENT.findall(whole))
        return self.elements.popleft()

    def open_raw(self, bus: str) -> None:
        """The handshake: greeting, open the bus, raw mode."""
        self.expect(b"< hi >")
        self.command(f"open {bus}")
        self.expect(b"< ok >")
        self.command("rawmode")
        self.expect(b"< ok >")

    def send(self, can_id: int, data: bytes) -> None:
        """Put one frame on the bus, as socketcand's `send` (lower-case unpadded hex)."""
        words = " ".join(f"{byte:x}" for byte in data)
        self.command(f"send {can_id:03X} {len(data)} {words}".rstrip())

    def frames(self, duration_s: float) -> list[Frame]:
        """Every frame received for `duration_s`."""
        frames: list[Frame] = []
        deadline = time.monotonic() + duration_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                element = self.next_element(remaining)
            except AssertionError:
                break
            if not element:
                break
            frame = parse_frame(element)
            if frame is not None:
                frames.append(frame)
        return frames

    def wait_for(self, can_id: int, timeout_s: float = 3.0, data: bytes | None = None) -> Frame:
        """The next frame with `can_id` (and `data`, if given)."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            element = self.next_element(remaining)
            assert element, "the server closed the connection"
            frame = parse_frame(element)
            if frame and frame.can_id == can_id and (data is None or frame.data == data):
                return frame
        raise AssertionError(f"no frame 0x{can_id:03X} {data!r} within {timeout_s} s")

    def wait_for_each(self, wanted: set[tuple[int, bytes]], timeout_s: float = 3.0) -> None:
        """Until each (id, data) in `wanted` has been seen, in any order."""
        missing = set(wanted)
        deadline = time.monotonic() + timeout_s
        while missing and (remaining := deadline - time.monotonic()) > 0:
            element = self.next_element(remaining)
            assert element, "the server closed the connection"
            frame = parse_frame(element)
            if frame is not None:
                missing.discard((frame.can_id, frame.data))
        assert not missing, f"not seen within {timeout_s} s: {sorted(missing)}"


def parse_frame(element: bytes) -> Frame | None:
    """A `< frame ... >` element as a Frame; None for any other element."""
    match = _FRAME.fullmatch(element)
    if match is None:
        return None
    can_id, secs, usecs, data = match.groups()
    return Frame(
        int(can_id, 16), int(secs) + int(usecs) / 1e6, bytes.fromhex(data.decode()), time.time()
    )
