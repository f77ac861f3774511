"""AlarmLog: durable append, replay after reopen, torn and corrupt lines, single writer."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from gcs_service.bus import alarm_log as alarm_log_module
from gcs_service.bus.alarm_log import AlarmLog, replay_file


def alarm(vehicle: str, seq: int, event: str = "raise") -> dict:
    return {"schema": "ftc.alarm/1", "vehicle": vehicle, "event": event, "kind": "fault",
            "t_s": 0.5 * seq, "statistic": 31.0, "threshold": 20.0, "channels": ["e_y0"],
            "seq": seq, "units": {"t_s": "s", "statistic": "1", "threshold": "1"}}


def test_append_is_on_disk_and_fsynced_before_returning(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "alarms.jsonl"
    synced: list[int] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(alarm_log_module.os, "fsync", recording_fsync)
    with AlarmLog(path) as log:
        synced.clear()
        log.append(alarm("uav1", 1))
        # Read through another descriptor while the log is still open: nothing is buffered.
        assert synced == [log._fd]
        assert json.loads(path.read_bytes()) == alarm("uav1", 1)


def test_reopen_replays_everything_and_continues_seq(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "alarms.jsonl"  # the directory is created
    with AlarmLog(path) as log:
        for seq in (1, 2, 3):
            log.append(alarm("uav1", seq))
        log.append(alarm("uav2", 1))
    with AlarmLog(path) as log:
        assert [d["seq"] for d in log.replay(vehicle="uav1")] == [1, 2, 3]
        assert list(log.replay()) == [alarm("uav1", 1), alarm("uav1", 2), alarm("uav1", 3),
                                      alarm("uav2", 1)]
        assert [d["seq"] for d in log.replay(since_seq=1, vehicle="uav1")] == [2, 3]
        assert (log.last_seq("uav1"), log.last_seq("uav2"), log.last_seq("uav9")) == (3, 1, 0)
    assert path.stat().st_mode & 0o077 == 0


def test_torn_trailing_line_is_ignored_then_cut(tmp_path: Path) -> None:
    path = tmp_path / "alarms.jsonl"
    with AlarmLog(path) as log:
        log.append(alarm("uav1", 1))
        log.append(alarm("uav1", 2))
    with path.open("ab") as f:  # a crash in the middle of the third write
        f.write(json.dumps(alarm("uav1", 3)).encode()[:25])
    assert [d["seq"] for d in replay_file(path)] == [1, 2]
    with AlarmLog(path) as log:
        assert log.last_seq("uav1") == 2
        log.append(alarm("uav1", 3))
    assert path.read_bytes().endswith(b"\n")
    assert [d["seq"] for d in replay_file(path)] == [1, 2, 3]


def test_file_holding_only_a_torn_line_reopens_empty(tmp_path: Path) -> None:
    path = tmp_path / "alarms.jsonl"
    path.write_bytes(b'{"schema":"ftc.al')
    with AlarmLog(path) as log:
        assert list(log.replay()) == []
    assert path.read_bytes() == b""


def test_corrupt_complete_line_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "alarms.jsonl"
    lines = [json.dumps(alarm("uav1", 1)), "not json", "[1, 2]", json.dumps(alarm("uav1", 2))]
    path.write_text("\n".join(lines) + "\n")
    assert [d["seq"] for d in replay_file(path)] == [1, 2]


def test_missing_file_replays_nothing(tmp_path: Path) -> None:
    assert list(replay_file(tmp_path / "absent.jsonl")) == []


def test_second_writer_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "alarms.jsonl"
    with AlarmLog(path):
        with pytest.raises(OSError, match="another writer"):
            AlarmLog(path)
    AlarmLog(path).close()  # released on close


def test_unserialisable_document_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "alarms.jsonl"
    with AlarmLog(path) as log:
        with pytest.raises(ValueError):
            log.append({**alarm("uav1", 1), "statistic": float("nan")})
    assert path.read_bytes() == b""


def test_append_after_close_raises(tmp_path: Path) -> None:
    log = AlarmLog(tmp_path / "alarms.jsonl")
    log.close()
    log.close()  # idempotent
    with pytest.raises(OSError, match="closed"):
        log.append(alarm("uav1", 1))


def test_open_alarms_are_the_raises_not_cleared_by_vehicle_and_kind(tmp_path: Path) -> None:
    from gcs_service.bus.alarm_log import alarms_only, open_alarms

    link = {**alarm("uav2", 1), "kind": "link"}
    operator = {"schema": "ftc.operator/1", "vehicle": "uav1", "action": "ack"}
    docs = [alarm("uav1", 1), link, operator, alarm("uav1", 2, "clear"), alarm("uav1", 3),
            {**alarm("uav1", 4), "kind": "link"}, {**alarm("uav1", 5, "clear"), "kind": "link"}]
    assert open_alarms(docs) == [link, alarm("uav1", 3)]
    assert operator not in alarms_only(docs) and len(alarms_only(docs)) == 6
    with AlarmLog(tmp_path / "a.jsonl") as log:
        for doc in docs:
            log.append(doc)
    with AlarmLog(tmp_path / "a.jsonl") as log:       # what a restarted service finds
        assert log.open_alarms() == [link, alarm("uav1", 3)]
        assert log.vehicles() == ["uav1", "uav2"]
        assert log.last_seq("uav1") == 5
