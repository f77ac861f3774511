"""The Foxglove live view: a Foxglove WebSocket server with one channel per vehicle and kind.

    with FoxgloveLive(("127.0.0.1", 0)) as live:       # port 0: the OS picks
        stream = DocumentStream(r, threshold, live.write, decimation=5)
        live.url                                       # ws://127.0.0.1:PORT

Invariants
----------
* Loopback by default; the server has its own ``foxglove.Context``, so two servers (or a
  server and anything else using the SDK) in one process never share channels.
* A vehicle's channels (every kind) are advertised on its first document, each with the JSON
  Schema of its kind, and messages carry the vehicle's time (``log_time``, ns).
* A document is serialised only while a client is subscribed to its channel.
"""

from __future__ import annotations

from typing import Any, Self

import foxglove

from ftc_common.errors import ConfigError
from gcs_service.viz.address import DEFAULT_PORT, Address
from gcs_service.viz.channels import KINDS, schema_of, split_topic


class FoxgloveLive:
    """A Foxglove WebSocket server; :meth:`write` is a DocumentStream's writer."""

    def __init__(
        self,
        address: Address = ("127.0.0.1", DEFAULT_PORT),
        name: str = "ftc-gcs",
        listener: Any = None,
    ) -> None:
        self.address = address
        self.name = name
        self.listener = listener
        """A ``foxglove.ServerListener`` (e.g. ``on_subscribe``), or None."""
        self.context: Any = None
        self.server: Any = None
        self._channels: dict[str, Any] = {}

    def __enter__(self) -> Self:
        self.context = foxglove.Context()
        host, port = self.address
        try:
            self.server = foxglove.start_server(
                name=self.name,
                host=host,
                port=port,
                context=self.context,
                server_listener=self.listener,
            )
        except Exception as exc:  # noqa: BLE001 - the SDK raises RuntimeError with its cause
            raise ConfigError(
                f"--foxglove {host}:{port}: cannot serve: {exc}"
            ) from None
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        server, self.server = self.server, None
        if server is not None:
            server.stop()
        for ch in self._channels.values():
            ch.close()
        self._channels = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.address[0]}:{self.port}"

    def channel(self, topic: str, kind: str) -> Any:
        """The channel of ``topic``; a vehicle's first document advertises every kind of it,
        so that a viewer's panels find their topics before the first alarm."""
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        parsed = split_topic(topic)
        wanted = (
            [(topic, kind)]
            if parsed is None
            else [(f"/{parsed[0]}/{k}", k) for k in KINDS]
        )
        for name, k in wanted:
            if name not in self._channels:
                self._channels[name] = foxglove.Channel(
                    name,
                    schema=schema_of(k),
                    context=self.context,
                    metadata={"schema": f"ftc.{k}/1"},
                )
        return self._channels[topic]

    def write(self, topic: str, kind: str, doc: dict[str, Any], t_ns: int) -> None:
        ch = self.channel(topic, kind)
        if ch.has_sinks():
            ch.log(doc, log_time=t_ns)
