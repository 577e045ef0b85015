"""Record and replay: python-can log formats (by file suffix) for CAN, a framed log (.fwlog) for UART."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from pathlib import Path

import can

from firmware_bridge.framing import crc16
from firmware_bridge.protocol import Frame, is_host_message
from firmware_bridge.transport import Transport

FWLOG_MAGIC = b"FWLOG1\n"


def _fwlog_record(frame: Frame) -> bytes:
    from cobs import cobs

    raw = struct.pack(">d", frame.timestamp) + frame.arbitration_id.to_bytes(2, "big") + frame.data
    return cobs.encode(raw + crc16(raw).to_bytes(2, "big")) + b"\x00"


class FramedLogWriter:
    """UART log: a magic line, then per frame COBS(timestamp f64 BE, id, data, CRC16) and 0x00."""

    def __init__(self, path: Path) -> None:
        self.f = path.open("wb")
        self.f.write(FWLOG_MAGIC)

    def __call__(self, frame: Frame) -> None:
        self.f.write(_fwlog_record(frame))

    def stop(self) -> None:
        self.f.close()


def read_fwlog(path: Path) -> Iterator[Frame]:
    """The frames of a `.fwlog`; a damaged record is a ValueError naming it and the expected layout."""
    data = path.read_bytes()
    if not data.startswith(FWLOG_MAGIC):
        raise ValueError(f"{path}: not a framed UART log (expected it to start with {FWLOG_MAGIC!r})")
    from cobs import cobs

    layout = "expected COBS(timestamp f64 + id u16 + data + CRC16-CCITT), each ending in 0x00"
    *blocks, tail = data[len(FWLOG_MAGIC) :].split(b"\x00")
    if tail:
        whole = len(data) - len(tail)
        raise ValueError(
            f"{path}: record {len(blocks) + 1} is cut off ({len(tail)} bytes and no closing 0x00: the recording "
            f"stopped mid-record); {layout}. The records before it end at byte {whole}: `truncate -s {whole}`"
            " on a copy keeps them"
        )
    for n, block in enumerate(blocks, start=1):
        try:
            raw = cobs.decode(block)
        except cobs.DecodeError as exc:
            raise ValueError(f"{path}: record {n} is not valid COBS ({exc}); {layout}") from None
        if len(raw) < 12:
            raise ValueError(f"{path}: record {n} has {len(raw)} bytes, expected at least 12; {layout}")
        if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "big"):
            raise ValueError(f"{path}: record {n} is corrupt (CRC mismatch); {layout}")
        (ts,) = struct.unpack(">d", raw[:8])
        yield Frame(int.from_bytes(raw[8:10], "big"), raw[10:-2], ts)


def is_fwlog(path: Path) -> bool:
    return path.suffix == ".fwlog"


def log_format(path: Path) -> str:
    """The suffix python-can picks a log's format by: the last one, or the last two when it is gzipped."""
    return "".join(path.suffixes).lower() if path.suffix.lower() == ".gz" else path.suffix.lower()


def can_log_formats() -> list[str]:
    """What python-can's own writer and reader tables both take here, so `record` makes no log `replay` refuses."""
    # .mf4 needs asammdf; gzipped, only the text formats (python-can refuses to gzip .blf and .db)
    writers, readers = can.io.MESSAGE_WRITERS, can.io.MESSAGE_READERS
    both = [s for s in writers if s in readers and (s != ".mf4" or can.io.mf4.asammdf is not None)]
    text = (can.io.generic.TextIOMessageWriter, can.io.generic.TextIOMessageReader)
    return both + [f"{s}.gz" for s in both if issubclass(writers[s], text[0]) and issubclass(readers[s], text[1])]


def check_can_log_name(path: Path) -> None:
    """Refuse, before the bus opens, a name under which `record` cannot make a CAN log `replay` reads back."""
    fmt, formats = log_format(path), can_log_formats()
    if fmt not in formats:
        raise ValueError(f"{path}: {_unrecordable(fmt)}; expected a CAN recording named *{', *'.join(formats)}")


def _unrecordable(fmt: str) -> str:
    """Why python-can cannot write, or read back, a log of this format here."""
    plain = fmt.removesuffix(".gz")
    if fmt == ".fwlog":
        return "a .fwlog is the framed log of a UART recording (-t uart:PORT); a CAN bus records to a python-can log"
    if plain == ".mf4" and can.io.mf4.asammdf is None:
        return "python-can reads and writes .mf4 only with asammdf, which is not installed here"
    if plain in can.io.MESSAGE_WRITERS and plain not in can.io.MESSAGE_READERS:
        return f"python-can writes {plain} but cannot read it back, so it could not be replayed"
    if fmt.endswith(".gz") and fmt.count(".") > 2:
        return "python-can takes a gzipped log only as NAME.FORMAT.gz, with no other dot in the name"
    if fmt.endswith(".gz") and plain in can.io.MESSAGE_WRITERS:
        return f"a gzipped {plain} is no log python-can writes and reads back: it gzips its text formats"
    if not fmt:
        return "a file without a suffix: python-can picks the log format by it"
    return f"python-can has no log format {fmt}"


class CanLogWriter:
    """Any python-can log format chosen by suffix that python-can reads back (can_log_formats)."""

    def __init__(self, path: Path) -> None:
        check_can_log_name(path)
        self.logger = can.Logger(str(path))

    def __call__(self, frame: Frame) -> None:
        self.logger(can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id,
                                data=frame.data, is_extended_id=False))  # fmt: skip

    def stop(self) -> None:
        self.logger.stop()


def record(transport: Transport, path: Path, duration: float | None, uart: bool) -> int:
    """Write every frame received for `duration` seconds (None: until Ctrl-C); returns the frame count."""
    try:
        writer = FramedLogWriter(path) if uart else CanLogWriter(path)
    except OSError as exc:
        raise ValueError(
            f"{path}: cannot write the recording ({exc.strerror or exc}); expected a file in a writable directory"
        ) from None
    n = 0
    end = None if duration is None else time.monotonic() + duration
    try:
        while end is None or time.monotonic() < end:
            f = transport.recv(0.05)
            if f is not None:
                writer(Frame(f.arbitration_id, f.data, f.timestamp or time.time()))
                n += 1
    except KeyboardInterrupt:
        pass
    finally:
        writer.stop()
    return n


def read_log(path: Path) -> list[Frame]:
    """Every frame of a framed UART log or of any python-can log, read and checked whole before any is sent."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such log file")
    try:
        path.open("rb").close()  # python-can's readers and read_fwlog would raise the bare errno
    except PermissionError as exc:  # bad input (exit 2); a failing disk (EIO) stays a failure
        raise ValueError(f"{path}: cannot read the log ({exc.strerror or exc}); expected a readable log file") from None
    dropped = 0
    if is_fwlog(path):
        frames = list(read_fwlog(path))
        expected = "expected a .fwlog such as `fwbridge record -t uart:PORT` writes"
    else:
        expected = f"expected a python-can {log_format(path) or 'log'} file such as `fwbridge record` writes"
        try:
            messages = list(can.LogReader(str(path)))
        except Exception as exc:  # python-can's readers raise whatever parsing hits: struct.error, BLFParseError, ...
            raise ValueError(f"{path}: not a readable CAN log ({exc}); {expected}") from None
        frames = [Frame(m.arbitration_id, bytes(m.data), m.timestamp) for m in messages
                  if not m.is_error_frame and not m.is_extended_id]  # fmt: skip
        dropped = len(messages) - len(frames)
    if frames:
        return frames
    if dropped:
        raise ValueError(
            f"{path}: its {dropped} frames are all 29-bit or error frames, which the wheel protocol does not use,"
            f" so nothing was sent; {expected}"
        )
    raise ValueError(
        f"{path}: no frames in its {path.stat().st_size} bytes, so nothing was sent; {expected} (or this is"
        " the recording of a silent bus: nothing to replay)"
    )


def replay(transport: Transport, path: Path, speed: float = 1.0, commands: bool = False) -> tuple[int, int]:
    """Send a log's frames with their original spacing divided by `speed` (0 = as fast as possible);
    the host's commands only with `commands`. Returns (frames sent, commands left out)."""
    frames = read_log(path)
    n, skipped, first, t0 = 0, 0, None, time.monotonic()
    for f in frames:
        if not commands and is_host_message(f):  # replayed, it would drive, arm or clear e-stops
            skipped += 1
            continue
        if speed > 0:
            first = f.timestamp if first is None else first
            delay = (f.timestamp - first) / speed - (time.monotonic() - t0)
            if delay > 0:
                time.sleep(delay)
        transport.send(f)
        n += 1
    return n, skipped
