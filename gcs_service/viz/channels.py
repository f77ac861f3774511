"""What a run is recorded and viewed as: one channel per vehicle and kind, each with the JSON
Schema of its ``ftc.*`` document, plus the raw MAVLink frames.

Invariants
----------
* The topic of a document is ``/<vehicle>/<kind>``, its schema the Zenoh contract's
  (:mod:`gcs_service.bus.contract`): a reader of Zenoh, of an MCAP file and of the Foxglove
  view reads the same documents.
* Time stamps are the vehicle's: ``log_time`` = the document's ``t_s`` in ns.
* :class:`DocumentStream` turns the protocol's events into documents, with nothing but
  arithmetic; its writers (an MCAP file, a Foxglove server) do the I/O.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from gcs_service.bus import documents as d
from gcs_service.bus.contract import load_schema

KINDS = (
    "output",
    "error",
    "u_add",
    "u_applied",
    "residual",
    "alarm",
    "status",
    "fault",
)
"""The document kinds of a vehicle, each one channel ``/<vehicle>/<kind>``."""
MAVLINK_RX, MAVLINK_TX = "/mavlink/rx", "/mavlink/tx"
"""The raw MAVLink 2 frames received and the datagrams sent, one message each."""
MAVLINK_ENCODING = "mavlink2"


def topic(vehicle: str, kind: str) -> str:
    return f"/{vehicle}/{kind}"


def split_topic(name: str) -> tuple[str, str] | None:
    """(vehicle, kind) of a document topic, None for another one."""
    parts = name.strip("/").split("/")
    if len(parts) == 2 and parts[1] in KINDS:
        return parts[0], parts[1]
    return None


def schema_of(kind: str) -> dict[str, Any]:
    """The JSON Schema of a kind's channel: the document's own. A status recorded without a
    Zenoh bus has no ``zenoh`` block (it describes the bus), so the channel's schema does not
    require it."""
    schema = load_schema(f"ftc.{kind}/1")
    if kind == "status":
        schema["required"] = [k for k in schema["required"] if k != "zenoh"]
    return schema


def schema_bytes(kind: str) -> bytes:
    return json.dumps(schema_of(kind), separators=(",", ":")).encode()


Write = Callable[[str, str, dict[str, Any], int], None]
"""``write(topic, kind, document, log_time_ns)``."""
WriteRaw = Callable[[str, bytes, int], None]
"""``write_raw(topic, frame, log_time_ns)``."""


class DocumentStream:
    """The service's events as documents, handed to writers.

    Parameters
    ----------
    r : the reference r the vehicles track (output units).
    threshold : the detector threshold, carried in every residual document.
    write, write_raw : where documents and raw frames go; ``write_raw`` None: no frames.
    decimation : every n-th sample's documents (alarms, status, faults: every one).
    """

    def __init__(
        self,
        r: Sequence[float],
        threshold: float | None,
        write: Write,
        write_raw: WriteRaw | None = None,
        decimation: int = 1,
    ) -> None:
        self.r = [float(v) for v in r]
        self.threshold = threshold
        self.write = write
        self.write_raw = write_raw
        self.decimation = decimation
        self.t_ns = 0
        """The newest vehicle time seen (ns): the stamp of frames, which carry none."""
        self._count: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def on_sample(self, vehicle: str, t_s: float, sample: Any, out: Any) -> None:
        t_ns = round(t_s * 1e9)
        self.t_ns = max(self.t_ns, t_ns)
        n = self._count.get(vehicle, 0)
        self._count[vehicle] = n + 1
        if n % self.decimation:
            return
        w = self.write
        if sample is not None:
            y = sample.y.tolist()
            w(
                topic(vehicle, "output"),
                "output",
                d.output_doc(vehicle, t_s, y, self.r),
                t_ns,
            )
            w(
                topic(vehicle, "error"),
                "error",
                d.error_doc(vehicle, t_s, y, self.r),
                t_ns,
            )
            w(
                topic(vehicle, "u_applied"),
                "u_applied",
                d.u_applied_doc(
                    vehicle, t_s, sample.u_mean.tolist(), sample.u_add_applied.tolist()
                ),
                t_ns,
            )
        w(
            topic(vehicle, "u_add"),
            "u_add",
            d.u_add_doc(vehicle, t_s, out.u_add.tolist()),
            t_ns,
        )
        w(
            topic(vehicle, "residual"),
            "residual",
            d.residual_doc(
                vehicle, t_s, out.e_y.tolist(), out.statistic, self.threshold
            ),
            t_ns,
        )

    def on_document(self, vehicle: str, kind: str, doc: dict[str, Any]) -> None:
        """An alarm, status or fault document (as published, or built here without a bus)."""
        t_ns = round(float(doc["t_s"]) * 1e9)
        self.write(topic(vehicle, kind), kind, doc, t_ns)

    def on_alarm(self, vehicle: str, event: dict[str, Any]) -> None:
        """An alarm without a bus: numbered here, as the bus numbers it."""
        seq = self._seq[vehicle] = self._seq.get(vehicle, 0) + 1
        self.on_document(vehicle, "alarm", d.alarm_doc(vehicle, event, seq))

    def on_frames(self, name: str, frames: Iterable[bytes]) -> None:
        if self.write_raw is None:
            return
        for frame in frames:
            self.write_raw(name, frame, self.t_ns)


def wall_ns() -> int:
    return time.time_ns()
