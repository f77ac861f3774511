"""``gcs-service monitor --foxglove``: the Foxglove live view fed from Zenoh, so that a viewer
needs no access to the service (only to its Zenoh documents, under their ACL).

Invariants
----------
* Zenoh's callbacks only enqueue; documents are checked and handed to the Foxglove server on
  the caller's thread.
* A document is forwarded only when its ``schema`` is ``ftc.<kind>/1`` for the key's last
  chunk, its ``vehicle`` is the key's vehicle chunk, and its ``t_s`` is a finite number (the
  message's time, in the vehicle's time base); anything else is counted in ``rejected``.
* The residual carries the threshold of the vehicle's latest status (the Zenoh stream keeps it
  there), so the view draws the statistic against its threshold as the service's own does.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ftc_common.errors import ConfigError
from gcs_service.bus.zenoh_bus import ZenohBusError, ZenohConfig, open_session
from gcs_service.viz.address import Address
from gcs_service.viz.channels import KINDS, topic
from gcs_service.viz.live import FoxgloveLive

_QUEUE_SIZE = 10_000
_POLL_S = 0.25


@dataclass
class BridgeCounts:
    forwarded: int = 0
    rejected: int = 0
    dropped: int = 0


def _check(
    key: str, payload: bytes, prefix: str
) -> tuple[str, str, dict[str, Any]] | None:
    parts = key.split("/")
    if len(parts) != len(prefix.split("/")) + 2:
        return None
    vehicle, kind = parts[-2], parts[-1]
    if kind not in KINDS:
        return None
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, ValueError):
        return None
    if (
        not isinstance(doc, dict)
        or doc.get("schema") != f"ftc.{kind}/1"
        or doc.get("vehicle") != vehicle
    ):
        return None
    t = doc.get("t_s")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        return None
    return vehicle, kind, doc


def run_bridge(
    cfg: ZenohConfig,
    address: Address,
    *,
    vehicles: str = "*",
    duration_s: float | None = None,
    ready: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
    listener: Any = None,
    forwarded: Callable[[str, str], None] | None = None,
) -> int:
    """Forward the service's documents from Zenoh to a Foxglove server until ``duration_s``,
    ``stop``, SIGINT or SIGTERM (``listener``: the server's ``foxglove.ServerListener``; ``forwarded(vehicle, kind)``:
    called after each document, for tests and embedding);
    0, 1 when the session cannot be opened, 2 when the server
    cannot listen there."""
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=_QUEUE_SIZE)
    counts = BridgeCounts()
    stop = stop or threading.Event()

    def on_sample(sample: Any) -> None:
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            counts.dropped += 1

    try:
        session = open_session(cfg)
    except ZenohBusError as exc:
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 1
    installed = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            installed.append((sig, signal.signal(sig, lambda *_: stop.set())))
    thresholds: dict[str, float | None] = {}
    try:
        live = FoxgloveLive(
            address, name="ftc-gcs-monitor", listener=listener
        ).__enter__()
    except ConfigError as exc:
        session.close()
        print(f"gcs-service monitor: {exc}", file=sys.stderr)
        return 2
    try:
        with live:
            sub = session.declare_subscriber(
                f"{cfg.key_prefix}/{vehicles}/*", on_sample
            )
            try:
                if ready is not None:
                    ready(live.url)
                deadline = None if duration_s is None else time.monotonic() + duration_s
                while not stop.is_set() and (
                    deadline is None or time.monotonic() < deadline
                ):
                    try:
                        key, payload = inbox.get(timeout=_POLL_S)
                    except queue.Empty:
                        continue
                    found = _check(key, payload, cfg.key_prefix)
                    if found is None:
                        counts.rejected += 1
                        continue
                    vehicle, kind, doc = found
                    if kind == "status":
                        thresholds[vehicle] = doc.get("threshold")
                    elif kind == "residual" and "threshold" not in doc:
                        doc["threshold"] = thresholds.get(vehicle)
                        doc.setdefault("units", {})["threshold"] = "1"
                    live.write(topic(vehicle, kind), kind, doc, round(doc["t_s"] * 1e9))
                    counts.forwarded += 1
                    if forwarded is not None:
                        forwarded(vehicle, kind)
            finally:
                sub.undeclare()
    finally:
        session.close()
        for sig, old in installed:
            signal.signal(sig, old)
    print(
        f"gcs-service monitor: forwarded {counts.forwarded} documents to Foxglove, "
        f"rejected {counts.rejected}, dropped {counts.dropped}",
        file=sys.stderr,
    )
    return 0
