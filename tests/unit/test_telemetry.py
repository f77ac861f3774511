"""Telemetry round trip: the one field mapping of docs/mavlink.md §3 as the vehicle packs it,
as the service assembles it from messages, and as the tlog reader unpacks it from payloads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.telemetry import telemetry_messages, telemetry_payloads
from ftc_common.mavlink.tlog import TlogWriter
from gcs_service.runs.live import read_vehicle_tlog
from gcs_service.service.mavlink_adapter import VEHICLE_COMPID, SampleAssembler
from support import f32

values = st.floats(-1e3, 1e3, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(rows=st.lists(st.tuples(st.lists(values, min_size=3, max_size=3),
                               st.lists(values, min_size=2, max_size=2),
                               st.lists(values, min_size=2, max_size=2), values),
                     min_size=1, max_size=6))
def test_packed_assembled_and_unpacked_agree(tmp_path_factory, rows) -> None:  # type: ignore[no-untyped-def]
    tmp: Path = tmp_path_factory.mktemp("telemetry")
    veh = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
    gcs = MavCodec(system_id=255, component_id=190)
    asm = SampleAssembler()
    with TlogWriter(tmp / "v.tlog") as tlog:
        for k, (y, u_mean, u_applied, q) in enumerate(rows):
            t_us = 4000 * (k + 1)
            frames = veh.encode_payloads(telemetry_payloads(t_us, y, u_mean, u_applied, q))
            # The packed payloads are the pymavlink messages, byte for byte.
            ref = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
            ref.mav.seq = (veh.mav.seq - 3) % 256
            assert frames == [ref.encode(m) for m in telemetry_messages(t_us, y, u_mean,
                                                                       u_applied, q)]
            tlog.write_many(frames, t_us=t_us)
            [sample] = asm.feed_datagram(gcs.decode(b"".join(frames)))
            assert sample.t_us == t_us
            assert sample.y.tolist() == [f32(v) for v in y]
            assert sample.u_mean.tolist() == [f32(v) for v in u_mean]
            assert sample.u_add_applied.tolist() == [f32(v) for v in u_applied]
    t, y_read, um_read, ua_read = read_vehicle_tlog(tmp / "v.tlog")
    np.testing.assert_array_equal(t, [4000e-6 * (k + 1) for k in range(len(rows))])
    np.testing.assert_array_equal(y_read, [[f32(v) for v in r[0]] for r in rows])
    np.testing.assert_array_equal(um_read, [[f32(v) for v in r[1]] for r in rows])
    np.testing.assert_array_equal(ua_read, [[f32(v) for v in r[2]] for r in rows])
