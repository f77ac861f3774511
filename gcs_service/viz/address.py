"""The ``--foxglove HOST:PORT`` address (no extra needed to parse it)."""

from __future__ import annotations

from ftc_common.errors import ConfigError

Address = tuple[str, int]
DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""


def parse_address(text: str, option: str = "--foxglove") -> Address:
    """``HOST:PORT``, ``:PORT`` or ``HOST`` (the default port); ConfigError otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_PORT)
    host = host or "127.0.0.1"
    if host == "localhost":
        host = "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535 or not host:
        raise ConfigError(
            f"{option} {text}: expected HOST:PORT, e.g. 127.0.0.1:{DEFAULT_PORT}"
        )
    return host, int(port)
