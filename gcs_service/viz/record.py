"""MCAP recordings of a run: every document of every vehicle, and the raw MAVLink frames.

    with McapRecorder(path, metadata={"config": ...}) as rec:
        stream = DocumentStream(r, threshold, rec.write, rec.write_raw)
    docs = read_documents(path)          # {topic: [document, ...]} in log-time order

Invariants
----------
* One channel per vehicle and kind (``/<vehicle>/<kind>``), JSON with the kind's JSON Schema
  (``jsonschema`` encoding, as Foxglove and PlotJuggler read it); ``/mavlink/rx`` and
  ``/mavlink/tx`` hold the raw MAVLink 2 frames, schemaless, encoding ``mavlink2``.
* ``log_time`` is the vehicle's time (ns); ``publish_time`` the wall clock when written.
* The file is finished (summary, statistics, index) when the recorder is closed, also on an
  exception; a file cut short by a kill is still readable up to its last chunk.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Self

from mcap.reader import make_reader
from mcap.writer import Writer

from ftc_common.errors import ConfigError
from gcs_service.viz.channels import MAVLINK_ENCODING, schema_bytes, wall_ns

PROFILE = ""
LIBRARY = "ftc-gcs"


def _json(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


class McapRecorder:
    """An MCAP file being written; :meth:`write` and :meth:`write_raw` are the writers of a
    :class:`~gcs_service.viz.channels.DocumentStream`."""

    def __init__(
        self, path: str | Path, metadata: Mapping[str, str] | None = None
    ) -> None:
        self.path = Path(path)
        self.metadata = dict(metadata or {})
        self._fh: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0

    def __enter__(self) -> Self:
        try:
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(
                f"--record {self.path}: cannot open: {exc.strerror}"
            ) from None
        self._writer = Writer(self._fh)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if self.metadata:
            self._writer.add_metadata("run", self.metadata)
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.finish()
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def _channel(self, topic: str, kind: str | None) -> int:
        found = self._channels.get(topic)
        if found is not None:
            return found
        assert self._writer is not None, "the recorder is not open"
        if kind is None:
            cid = self._writer.register_channel(topic, MAVLINK_ENCODING, 0)
        else:
            sid = self._schemas.get(kind)
            if sid is None:
                sid = self._schemas[kind] = self._writer.register_schema(
                    f"ftc.{kind}/1", "jsonschema", schema_bytes(kind)
                )
            cid = self._writer.register_channel(topic, "json", sid)
        self._channels[topic] = cid
        return cid

    def _add(self, cid: int, data: bytes, t_ns: int) -> None:
        assert self._writer is not None
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(
            cid, log_time=t_ns, data=data, publish_time=wall_ns(), sequence=seq
        )
        self.messages += 1

    def write(self, topic: str, kind: str, doc: dict[str, Any], t_ns: int) -> None:
        data = json.dumps(
            doc, separators=(",", ":"), allow_nan=False, default=_json
        ).encode()
        self._add(self._channel(topic, kind), data, t_ns)

    def write_raw(self, topic: str, frame: bytes, t_ns: int) -> None:
        self._add(self._channel(topic, None), bytes(frame), t_ns)


# -- reading -----------------------------------------------------------------------------------


def iter_messages(
    path: str | Path, topics: Sequence[str] | None = None
) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, message encoding, log_time ns, data) of every message (of ``topics`` only,
    when given), in log-time order."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        wanted = None if topics is None else list(topics)
        for _schema, channel, message in reader.iter_messages(
            topics=wanted, log_time_order=True
        ):
            yield (
                channel.topic,
                channel.message_encoding,
                message.log_time,
                message.data,
            )


def read_documents(
    path: str | Path, topics: Sequence[str] | None = None
) -> dict[str, list[dict[str, Any]]]:
    """Every JSON document of a recording (of ``topics`` only, when given), by topic, in
    log-time order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, encoding, _t, data in iter_messages(path, topics):
        if encoding == "json":
            out.setdefault(name, []).append(json.loads(data))
    return out


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``run`` metadata record of a recording (empty if none)."""
    with open(path, "rb") as fh:
        for record in make_reader(fh).iter_metadata():
            if record.name == "run":
                return dict(record.metadata)
    return {}


def channel_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic, from the file's statistics."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        raise ConfigError(f"{path}: an MCAP file without a summary (was it cut short?)")
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}
