"""The transport interface every link uses: whole frames in and out, errors as TransportError."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from urllib.parse import parse_qsl

from firmware_bridge.protocol import Frame

URL_FORMS = (
    "can:INTERFACE:CHANNEL (e.g. can:socketcan:can0, can:slcan:/dev/ttyACM0, can:virtual:lab)"
    " or uart:PORT (e.g. uart:/dev/ttyUSB0, uart:loop://)"
)


class TransportError(OSError):
    """The link failed (bus error, unplugged adapter, closed port); the host stops and reconnects."""


class TransportUrlError(TransportError, ValueError):
    """The interface refuses the URL itself (an option or value it does not take, an interface not installed as
    such): bad input, which the CLIs report as such (exit 2), not a link that failed."""


@dataclass(frozen=True, slots=True)
class TransportUrl:
    """A parsed transport URL: scheme (can/uart), python-can interface, channel or port, and options."""

    scheme: str
    interface: str
    channel: str
    options: dict[str, int | float | str] = field(default_factory=dict)
    text: str = ""


def _value(v: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            continue
    return {"true": True, "false": False}.get(v.lower(), v)


def parse_url(url: str) -> TransportUrl:
    """Split a transport URL; options after '?' become typed keyword arguments of the interface."""
    base, _, query = url.partition("?")
    options: dict[str, int | float | str] = {}
    for k, v in parse_qsl(query, keep_blank_values=True):
        if not k:  # python-can's virtual bus took a nameless keyword without a word
            raise ValueError(f"transport {url!r}: an option without a name ('={v}'); expected NAME=VALUE after '?'")
        if not v.strip():  # dropped, `?bitrate=` opened the bus at the default rate and said nothing
            raise ValueError(f"transport {url!r}: option {k!r} has no value; expected NAME=VALUE after '?'")
        if k in options:  # the last one won, and the first was lost without a word
            raise ValueError(f"transport {url!r}: option {k!r} given twice; expected each once")
        options[k] = _value(v)
    scheme, _, rest = base.partition(":")
    if scheme == "can":
        interface, sep, channel = rest.partition(":")
        if not (interface and sep and channel):
            raise ValueError(f"transport {url!r}: expected {URL_FORMS}")
        return TransportUrl("can", interface, channel, options, url)
    if scheme == "uart" and rest:
        return TransportUrl("uart", "serial", rest, options, url)
    raise ValueError(f"transport {url!r}: expected {URL_FORMS}")


class Transport(ABC):
    """Frames to and from one bus or serial link."""

    url: TransportUrl

    @abstractmethod
    def send(self, frame: Frame) -> None:
        """Send one frame now; raise TransportError when the link cannot."""

    @abstractmethod
    def recv(self, timeout: float | None) -> Frame | None:
        """The next frame, or None after timeout seconds; raise TransportError on a link error."""

    @abstractmethod
    def close(self) -> None:
        """Release the bus or port; safe to call twice."""

    def bad_frames(self) -> int:
        """Frames received but rejected (CRC, framing, error frames), never acted on."""
        return 0

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
