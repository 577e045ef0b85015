"""The adapter side of the Lawicel SLCAN ASCII protocol: enough of it for python-can's slcan interface."""

from __future__ import annotations

from firmware_bridge.protocol import Frame

OK, ERROR = b"\r", b"\a"


class SlcanDevice:
    """Parses host command lines (O, C, S, V, N, F, t, ...) and formats received frames as t-lines."""

    def __init__(self) -> None:
        self.open = False
        self.bitrate_code: str | None = None
        self.bad_lines = 0
        self._buf = bytearray()

    def feed(self, data: bytes) -> tuple[bytes, list[Frame]]:
        """Host bytes -> (reply bytes, frames the host transmits on the bus)."""
        self._buf += data
        reply = bytearray()
        frames: list[Frame] = []
        while b"\r" in self._buf:
            line, _, rest = bytes(self._buf).partition(b"\r")
            self._buf = bytearray(rest)
            answer, frame = self._line(line.decode("ascii", "replace"))
            reply += answer
            if frame is not None:
                frames.append(frame)
        return bytes(reply), frames

    def _line(self, line: str) -> tuple[bytes, Frame | None]:
        if not line:
            return OK, None
        cmd = line[0]
        if cmd == "O" or cmd == "L":
            self.open = True
            return OK, None
        if cmd == "C":
            self.open = False
            return OK, None
        if cmd in "Ss" and not self.open:
            self.bitrate_code = line
            return OK, None
        if cmd == "V":
            return b"V1013\r", None
        if cmd == "N":
            return b"NEMU1\r", None
        if cmd == "F":
            return b"F00\r", None
        if cmd in "YZ":
            return OK, None
        if cmd == "t" and self.open:
            frame = _standard_frame(line)
            if frame is None:
                self.bad_lines += 1
                return ERROR, None
            return b"z\r", frame
        self.bad_lines += 1
        return ERROR, None

    @staticmethod
    def encode(frame: Frame) -> bytes:
        return f"t{frame.arbitration_id:03X}{len(frame.data)}{frame.data.hex().upper()}\r".encode()


HEX = frozenset("0123456789abcdefABCDEF")


def _standard_frame(line: str) -> Frame | None:
    """`tIIILDD..`: three hex digits of id, a length 0-8, exactly that many hex byte pairs; None otherwise."""
    if len(line) < 5 or not set(line[1:4]) <= HEX or line[4] not in "012345678":
        return None
    dlc, data = int(line[4]), line[5:]
    if len(data) != 2 * dlc or not set(data) <= HEX:
        return None
    return Frame(int(line[1:4], 16), bytes.fromhex(data))
