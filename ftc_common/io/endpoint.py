"""What both processes do at their edges the same way: read their endpoint URLs, and say
where they listen.

* ``--listen`` takes a ``udpin://HOST:PORT`` URL, peers (``--vehicle`` of the service,
  ``--peer`` of the vehicle) ``udpout://HOST:PORT`` URLs, or pymavlink's ``udpin:HOST:PORT``
  and ``udpout:HOST:PORT`` with the same meaning; anything else is refused with one line
  naming the option.
* Once bound, a process writes one JSON line to stdout, ``{"event":"listening","host":...,
  "port":...}`` plus its own fields; a parent process reads it to learn the port the OS
  picked.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any, TextIO

from ftc_common.errors import ConfigError
from ftc_common.io.udp import Address, parse_mavlink_url


def listen_address(url: str, option: str = "--listen") -> Address:
    """The address of a ``udpin://HOST:PORT`` URL; ConfigError naming ``option`` otherwise."""
    parsed = parse_mavlink_url(url)
    if parsed.mode != "udpin":
        raise ConfigError(f"{option} {url}: expected udpin://HOST:PORT")
    return parsed.address


def peer_addresses(urls: Iterable[str], option: str, *, required: bool = False) -> list[Address]:
    """The addresses of ``udpout://HOST:PORT`` URLs; ConfigError naming ``option`` for any
    other form, or for none at all when ``required``."""
    out = []
    for url in urls:
        parsed = parse_mavlink_url(url)
        if parsed.mode != "udpout":
            raise ConfigError(f"{option} {url}: expected udpout://HOST:PORT")
        out.append(parsed.address)
    if required and not out:
        raise ConfigError(f"{option}: at least one endpoint udpout://HOST:PORT is needed")
    return out


def print_listening(stream: TextIO, addr: Address, **extra: Any) -> None:
    """Write the single JSON line a parent process reads to learn the bound address."""
    line = {"event": "listening", "host": addr[0], "port": addr[1], **extra}
    stream.write(json.dumps(line, separators=(",", ":")) + "\n")
    stream.flush()
