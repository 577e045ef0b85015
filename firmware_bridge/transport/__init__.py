"""Transports chosen by URL (`can:INTERFACE:CHANNEL[?opt=val]`, `uart:PORT`), as python-can picks interfaces."""

from __future__ import annotations

from firmware_bridge.transport.base import Transport, TransportError, TransportUrl, TransportUrlError, parse_url


def open_transport(url: str) -> Transport:
    """Open the transport a URL names; a malformed URL is a ValueError that shows the accepted forms."""
    parsed = parse_url(url)
    if parsed.scheme == "can":
        from firmware_bridge.transport.can_bus import CanTransport

        return CanTransport(parsed)
    from firmware_bridge.transport.uart import UartTransport

    return UartTransport(parsed)


__all__ = ["Transport", "TransportError", "TransportUrl", "TransportUrlError", "open_transport", "parse_url"]
