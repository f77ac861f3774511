"""Tests of ftc_common.mavlink.tlog: record format, round trip, pymavlink compatibility, crash tails."""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before mavutil is imported (trap P1); tests only

import threading  # noqa: E402

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from ftc_common.errors import LinkError  # noqa: E402
from ftc_common.mavlink.codec import MavCodec  # noqa: E402
from ftc_common.mavlink.signing import SigningConfig  # noqa: E402
from ftc_common.mavlink.tlog import (TlogWriter, frame_ids, frame_length, read_tlog,  # noqa: E402
                                     stamps_us)

T0_US = 1_700_000_000_000_000


def session_frames() -> list[bytes]:
    """A signed vehicle side and an unsigned GCS side, as one recorded session would see."""
    clock = lambda: T0_US  # noqa: E731
    vehicle = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=bytes(range(32))), now_us=clock)
    gcs = MavCodec(system_id=255, component_id=190, now_us=clock)
    return [
        vehicle.encode(vehicle.mav.heartbeat_encode(2, 12, 0, 0, 4)),
        vehicle.encode(vehicle.mav.attitude_encode(10, 0.5, -0.25, 1.5, 0, 0, 0)),
        gcs.encode(gcs.mav.set_actuator_control_target_encode(1, 0, 1, 1, [0.5] * 8)),
        gcs.encode(gcs.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
        gcs.encode(gcs.mav.param_set_encode(1, 1, b"FTC_GAIN", 0.75, 9)),
    ]


def write_session(path: Path) -> list[tuple[int, bytes]]:
    records = [(T0_US + 20_000 * i, f) for i, f in enumerate(session_frames())]
    with TlogWriter(path) as w:
        for t_us, frame in records:
            w.write(frame, t_us=t_us)
        assert w.records == len(records)
    return records


def test_record_layout(tmp_path: Path) -> None:
    path = tmp_path / "s.tlog"
    frame = session_frames()[0]
    with TlogWriter(path) as w:
        w.write(frame, t_us=0x0102030405060708)
    assert path.read_bytes() == bytes.fromhex("0102030405060708") + frame


def test_round_trip_and_append(tmp_path: Path) -> None:
    path = tmp_path / "s.tlog"
    first = write_session(path)
    second = write_session(path)  # a second session appends, it does not truncate
    assert list(read_tlog(path)) == first + second


def test_mavlink1_frames_are_read(tmp_path: Path) -> None:
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    v1 = sender.heartbeat_encode(2, 12, 0, 0, 4).pack(sender, force_mavlink1=True)
    assert frame_length(v1) == len(v1) == 17
    path = tmp_path / "v1.tlog"
    with TlogWriter(path) as w:
        w.write(v1, t_us=5)
        w.write(session_frames()[1], t_us=6)
    assert [t for t, _ in read_tlog(path)] == [5, 6]


def test_pymavlink_reads_what_we_write(tmp_path: Path) -> None:
    path = tmp_path / "session.tlog"
    records = write_session(path)
    conn = mavutil.mavlink_connection(str(path))
    got = []
    try:
        while (m := conn.recv_match(blocking=False)) is not None:
            if m.get_type() != "BAD_DATA":
                got.append((round(m._timestamp * 1e6), m.get_type()))
    finally:
        conn.close()
    names = ["HEARTBEAT", "ATTITUDE", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "PARAM_SET"]
    assert got == [(t, n) for (t, _), n in zip(records, names, strict=True)]


def test_truncated_tail_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / "crash.tlog"
    records = write_session(path)
    data = path.read_bytes()
    for cut in (1, 5, 8 + 2, 8 + 20):  # inside the timestamp, inside the header, inside the frame
        path.write_bytes(data[: len(data) - len(records[-1][1]) - 8 + cut])
        assert list(read_tlog(path)) == records[:-1]


def test_not_a_tlog(tmp_path: Path) -> None:
    path = tmp_path / "junk.tlog"
    path.write_bytes(bytes(8) + b"\x00" * 30)
    with pytest.raises(LinkError, match="offset 0"):
        list(read_tlog(path))


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "s.tlog"
    frame = session_frames()[0]
    with TlogWriter(path) as w:
        with pytest.raises(LinkError):
            w.write(frame[:-1], t_us=1)  # not a whole frame
        with pytest.raises(LinkError):
            w.write(frame + frame, t_us=1)  # two frames: write them one by one
        with pytest.raises(LinkError):
            w.write(b"garbage", t_us=1)
        with pytest.raises(LinkError):
            w.write(frame, t_us=-1)
    with pytest.raises(LinkError, match="not open"):
        w.write(frame, t_us=1)
    assert path.read_bytes() == b""


def test_unwritable_path_is_link_error(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="cannot open"), TlogWriter(tmp_path / "missing-dir" / "s.tlog"):
        pass


def test_records_reach_the_file_by_the_flush_interval_and_on_close(tmp_path: Path) -> None:
    path = tmp_path / "s.tlog"
    frames = session_frames()
    with TlogWriter(path, flush_interval_us=100_000) as w:
        w.write(frames[0], t_us=T0_US)                 # the first record is flushed at once
        assert [f for _, f in read_tlog(path)] == frames[:1]
        w.write(frames[1], t_us=T0_US + 50_000)        # within the interval: buffered
        assert [f for _, f in read_tlog(path)] == frames[:1]
        w.write(frames[2], t_us=T0_US + 100_000)       # interval reached: everything so far
        assert [f for _, f in read_tlog(path)] == frames[:3]
        w.write(frames[3], t_us=T0_US + 120_000)
    assert [f for _, f in read_tlog(path)] == frames[:4]   # close flushes the rest


def test_write_many_is_write_one_by_one(tmp_path: Path) -> None:
    frames = session_frames()
    one, many = tmp_path / "one.tlog", tmp_path / "many.tlog"
    with TlogWriter(one) as w:
        for f in frames:
            w.write(f, t_us=T0_US)
    with TlogWriter(many) as w:
        w.write_many(frames, t_us=T0_US)
        w.write_many([], t_us=T0_US)
        assert w.records == len(frames)
    assert many.read_bytes() == one.read_bytes()


def test_write_many_writes_nothing_if_one_frame_is_bad(tmp_path: Path) -> None:
    frames = session_frames()
    path = tmp_path / "s.tlog"
    with TlogWriter(path) as w:
        with pytest.raises(LinkError, match="does not match its header"):
            w.write_many([frames[0], frames[1][:-1], frames[2]], t_us=T0_US)
        assert w.records == 0
    assert path.read_bytes() == b""


def test_frame_ids_read_the_mavlink2_header() -> None:
    frames = session_frames()
    assert frame_ids(frames[0]) == (1, mavlink2.MAVLINK_MSG_ID_HEARTBEAT)
    assert frame_ids(frames[2]) == (255, mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET)
    sender = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    v1 = sender.heartbeat_encode(2, 12, 0, 0, 4).pack(sender, force_mavlink1=True)
    assert frame_ids(v1) is None
    assert frame_ids(frames[0][:11]) is None


def _reference_read(path: Path, sysid: int) -> list[tuple]:
    """read_vehicle_tlog's rows, decoded by pymavlink (CRC checked; bad frames skipped)."""
    mav = mavlink2.MAVLink(None)
    att, pos, rows = {}, {}, []
    for _t, frame in read_tlog(path):
        try:
            msg = mav.decode(bytearray(frame))
        except Exception:  # noqa: BLE001
            continue
        if msg.get_srcSystem() != sysid:
            continue
        name = msg.get_type()
        if name == "ATTITUDE":
            att[msg.time_boot_ms] = msg.pitch
        elif name == "LOCAL_POSITION_NED":
            pos[msg.time_boot_ms] = (msg.vx, msg.vz)
        elif name == "ACTUATOR_CONTROL_TARGET":
            ms = msg.time_usec // 1000
            if ms in att and ms in pos:
                c = msg.controls
                rows.append((msg.time_usec * 1e-6, *pos.pop(ms), att.pop(ms), *c[:4]))
    return sorted(rows)


def test_the_vehicle_recording_reads_as_pymavlink_decodes_it(tmp_path: Path) -> None:
    """Signed and unsigned samples, all-zero values (truncated payloads), a second vehicle,
    other messages, and a frame with a bad CRC: the same rows as pymavlink gives."""
    import numpy as np

    from ftc_common.mavlink.telemetry import telemetry_payloads
    from gcs_service.runs.live import read_vehicle_tlog

    clock = lambda: T0_US  # noqa: E731
    signed = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=bytes(range(32))),
                      now_us=clock)
    plain = MavCodec(system_id=1, component_id=1, now_us=clock)
    other = MavCodec(system_id=2, component_id=1, now_us=clock)
    path = tmp_path / "v.tlog"
    rng = np.random.default_rng(7)
    with TlogWriter(path) as w:
        for k in range(1, 60):
            codec = signed if k % 2 else plain
            values = (0.0, 0.0, 0.0) if k % 7 == 0 else tuple(rng.normal(size=3))
            frames = codec.encode_payloads(telemetry_payloads(
                k * 4000, values, tuple(rng.normal(size=2)), (0.0, 0.0) if k % 5 else (0.1, -0.2)))
            if k == 30:
                frames[1] = frames[1][:-3] + bytes([frames[1][-3] ^ 0xFF]) + frames[1][-2:]
            w.write_many(frames, t_us=T0_US + k)
            w.write(other.encode(other.mav.attitude_encode(k * 4, 1.0, 2.0, 3.0, 0, 0, 0)),
                    t_us=T0_US + k)
            w.write(codec.encode(codec.mav.heartbeat_encode(2, 12, 0, 0, 4)), t_us=T0_US + k)
    t, y, u_mean, u_applied = read_vehicle_tlog(path)
    ref = _reference_read(path, 1)
    assert len(ref) == 58                      # sample 30 lost its LOCAL_POSITION_NED
    assert np.array_equal(np.column_stack([t, y, u_mean, u_applied]), np.array(ref))


def test_sample_clock_stamps_in_simulated_time() -> None:
    """Before the first sample, the wall clock; then the wall time at that sample plus the
    simulated time since, whatever the wall clock does; never backwards."""
    from ftc_common.mavlink.tlog import SampleClock

    c = SampleClock()
    assert c.stamp(T0_US) == T0_US and c.stamp(T0_US + 5) == T0_US + 5
    c.observe(8_000, T0_US + 10)                    # first sample: the stamps go on from here
    assert c.stamp(T0_US + 10) == T0_US + 10
    c.observe(12_000, T0_US + 11)                   # 4 ms simulated in 1 µs of wall time
    assert c.stamp(T0_US + 11) == c.stamp(T0_US + 10**9) == T0_US + 10 + 4_000
    c.observe(4_000, T0_US + 12)                    # older (a restarted vehicle): held
    assert c.stamp(T0_US + 12) == T0_US + 10 + 4_000
    c.observe(16_000, T0_US + 13)
    assert c.stamp(T0_US + 13) == T0_US + 10 + 8_000


def test_stamps_of_one_message_from_one_system(tmp_path: Path) -> None:
    path = tmp_path / "s.tlog"
    records = write_session(path)                # ATTITUDE from system 1 is the second record
    with TlogWriter(path) as w:                  # appended: another ATTITUDE, from system 2
        other = MavCodec(system_id=2, component_id=1)
        w.write(other.encode(other.mav.attitude_encode(10, 0, 0, 0, 0, 0, 0)), t_us=T0_US + 1)
        w.write(records[1][1], t_us=T0_US + 2)
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE
    assert stamps_us(path, 1, att) == [records[1][0], T0_US + 2]
    assert stamps_us(path, 2, att) == [T0_US + 1]
    assert stamps_us(path, 1, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS) == []


# -- written on a thread of its own (background=True) -------------------------------------------

class _HeldFile:
    """A file whose writes wait for ``release`` (the writer thread's), recording who wrote."""

    def __init__(self, f: object, release: "threading.Event") -> None:
        self._f, self._release, self.writers = f, release, []

    def write(self, data: bytes) -> int:
        self.writers.append(threading.current_thread().name)
        assert self._release.wait(10.0), "the test never released the write"
        return self._f.write(data)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self._f, name)


def test_a_background_tlog_is_the_same_file_and_never_holds_the_caller(tmp_path: Path) -> None:
    records = [(T0_US + 60_000 * i, f) for i, f in enumerate(session_frames() * 4)]
    release = threading.Event()
    w = TlogWriter(tmp_path / "bg.tlog", background=True)
    w.open()
    held = _HeldFile(w._f, release)
    w._f = held  # type: ignore[assignment]
    for t_us, frame in records:      # flushes fall due every 100 ms of stamps: handed over
        w.write(frame, t_us=t_us)    # returns although the writer's write is held
    assert w.records == len(records)
    assert (tmp_path / "bg.tlog").stat().st_size == 0
    release.set()
    w.close()
    assert set(held.writers) == {"tlog-writer"}
    write_path = tmp_path / "fg.tlog"
    with TlogWriter(write_path) as fg:
        for t_us, frame in records:
            fg.write(frame, t_us=t_us)
    assert (tmp_path / "bg.tlog").read_bytes() == write_path.read_bytes()
    assert list(read_tlog(tmp_path / "bg.tlog")) == records


def test_a_background_tlog_failure_is_raised_by_the_next_write_and_by_close(
        tmp_path: Path) -> None:
    frame = session_frames()[0]

    class Failing:
        def write(self, data: bytes) -> int:
            raise OSError(28, "No space left on device")

        def flush(self) -> None:
            pass

        def close(self) -> None:
            pass

    w = TlogWriter(tmp_path / "full.tlog", background=True, flush_interval_us=0)
    w.open()
    w._f.close()  # type: ignore[union-attr]
    w._f = Failing()  # type: ignore[assignment]
    w.write(frame, t_us=T0_US)                         # handed over; fails on the thread
    with w._cond:                                      # until the thread has tried it
        assert w._cond.wait_for(lambda: w._error is not None, timeout=10.0)
    with pytest.raises(LinkError, match="No space left on device"):
        w.write(frame, t_us=T0_US + 1)
    w.write(frame, t_us=T0_US + 2)                     # reported once; this one fails too
    with pytest.raises(LinkError, match="No space left on device"):
        w.close()


def test_a_background_tlog_drops_records_when_far_behind(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import ftc_common.mavlink.tlog as tlog_mod
    monkeypatch.setattr(tlog_mod, "MAX_BEHIND_BYTES", 100)
    release = threading.Event()
    frame = session_frames()[1]
    w = TlogWriter(tmp_path / "slow.tlog", background=True, flush_interval_us=0)
    w.open()
    w._f = _HeldFile(w._f, release)  # type: ignore[assignment]
    w.write(frame, t_us=T0_US)                         # taken by the thread, held there
    with pytest.raises(LinkError, match="records dropped"):
        for i in range(1, 10):
            w.write(frame, t_us=T0_US + i)
    assert w.dropped >= 1
    release.set()
    w.close()
    assert len(list(read_tlog(tmp_path / "slow.tlog"))) == w.records - w.dropped
