"""The service's events to documents and frames, for a recording or a live view.

The adapter (:class:`gcs_service.service.app.Service`) hands every batch of events and the
datagrams it sent to each sink's :meth:`ServiceSink.consume`; nothing else of the service
knows of recording or viewing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from gcs_service.bus.documents import fault_doc, status_doc
from gcs_service.service.protocol import (
    AlarmChanged,
    FaultStateReported,
    FramesReceived,
    SampleAnswered,
    SamplesAnswered,
    StatusReport,
)
from gcs_service.viz.channels import MAVLINK_RX, MAVLINK_TX, DocumentStream


class _Row:
    """One row of a :class:`SamplesAnswered` as a sample and an outcome (the fields
    :meth:`DocumentStream.on_sample` reads)."""

    __slots__ = ("e_y", "statistic", "u_add", "u_add_applied", "u_mean", "y")

    def __init__(self, ev: SamplesAnswered, j: int) -> None:
        self.y, self.u_mean, self.u_add_applied = ev.y[j], ev.u_mean[j], ev.u_add_applied[j]
        self.u_add, self.e_y, self.statistic = ev.u_add[j], ev.e_y[j], float(ev.statistic[j])


class ServiceSink:
    """Feeds one :class:`DocumentStream` from the service's events."""

    def __init__(self, stream: DocumentStream) -> None:
        self.stream = stream

    def consume(self, events: Sequence[Any], sent: Sequence[tuple[bytes, Any]]) -> None:
        stream = self.stream
        # Frames carry no time: they are stamped with the newest sample of their batch (a
        # datagram's frames come with the sample they make, and the correction answering it).
        for ev in events:
            if type(ev) is SampleAnswered:
                stream.t_ns = max(stream.t_ns, round(ev.output.t_s * 1e9))
            elif type(ev) is SamplesAnswered and len(ev.t_s):
                stream.t_ns = max(stream.t_ns, round(float(ev.t_s.max()) * 1e9))
        for ev in events:
            kind = type(ev)
            if kind is SampleAnswered:
                stream.on_sample(ev.vehicle, ev.output.t_s, ev.sample, ev.output)
            elif kind is SamplesAnswered:
                for j, vehicle in enumerate(ev.vehicles):
                    row = _Row(ev, j)
                    stream.on_sample(vehicle, float(ev.t_s[j]), row, row)
            elif kind is FramesReceived:
                stream.on_frames(MAVLINK_RX, ev.frames)
            elif kind is AlarmChanged:
                stream.on_alarm(ev.vehicle, ev.alarm.as_dict())
            elif kind is StatusReport:
                stream.on_document(
                    ev.vehicle, "status", status_doc(ev.vehicle, ev.document)
                )
            elif kind is FaultStateReported:
                stream.on_document(ev.vehicle, "fault", fault_doc(ev.vehicle, ev.state))
        if sent:
            stream.on_frames(MAVLINK_TX, [data for data, _ in sent])

    def close(self) -> None:
        """Nothing to release here; the writers are closed by whoever opened them."""
