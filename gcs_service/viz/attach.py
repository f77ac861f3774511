"""Attach a recording and a live view to a running service (``gcs-service run --record FILE
--foxglove [HOST:PORT]``).

Imported by the service only when one of the two is asked for; the extras it needs are then
imported here.
"""

from __future__ import annotations

import json
from contextlib import ExitStack
from typing import Any

from ftc_common.model.discrete import reference
from gcs_service.viz.channels import DocumentStream
from gcs_service.viz.sink import ServiceSink


def run_metadata(service: Any) -> dict[str, str]:
    """What a recording says of its run, enough to read it without the configuration."""
    cfg, gains, opts = service.cfg, service.gains, service.opts
    return {
        "config": str(cfg.source),
        "gain_set": str(gains.name),
        "gamma": json.dumps(None if not opts.enabled else service.gamma.tolist()),
        "ftc_enabled": json.dumps(bool(opts.enabled)),
        "reference": json.dumps(reference(cfg.plant, cfg.scenario.u_ref).tolist()),
        "dt_s": repr(float(cfg.rates.dt_s)),
        "threshold": repr(float(service.protocol.detector.threshold)),
    }


def attach(service: Any, opts: Any, stack: ExitStack) -> dict[str, Any]:
    """Open what ``opts`` asks for, attach it to ``service``, register its closing on
    ``stack``; the fields the listening line adds (``foxglove``: the server's URL)."""
    info: dict[str, Any] = {}
    r = reference(service.cfg.plant, service.cfg.scenario.u_ref).tolist()
    threshold = float(service.protocol.detector.threshold)
    if opts.record is not None:
        from gcs_service.viz.record import McapRecorder

        rec = stack.enter_context(McapRecorder(opts.record, run_metadata(service)))
        service.add_sink(
            ServiceSink(DocumentStream(r, threshold, rec.write, rec.write_raw))
        )
    if opts.foxglove is not None:
        from gcs_service.viz.live import FoxgloveLive

        live = stack.enter_context(FoxgloveLive(opts.foxglove, name=opts.service_name))
        service.add_sink(
            ServiceSink(
                DocumentStream(
                    r, threshold, live.write, decimation=opts.foxglove_decimation
                )
            )
        )
        info["foxglove"] = live.url
    return info
