"""Tests of ftc_common.mavlink.signing: key hygiene, key files, timestamp persistence."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from ftc_common.errors import ConfigError, SigningError
from ftc_common.mavlink.codec import MavCodec
from ftc_common.mavlink.signing import (
    SIGNING_EPOCH_UNIX_US,
    SigningConfig,
    SigningState,
    load_key_file,
    unix_us_to_signing_ts,
)

KEY = bytes.fromhex("a1b2c3d4e5f60718293a4b5c6d7e8f90" "0f1e2d3c4b5a69788796a5b4c3d2e1f0")
T0_US = 1_700_000_000_000_000
MINUTE_US = 60_000_000


class FakeClock:
    def __init__(self, t_us: int = T0_US) -> None:
        self.t_us = t_us

    def __call__(self) -> int:
        return self.t_us


def key_forms(key: bytes) -> list[str]:
    return [key.hex(), key.hex().upper(), repr(key), str(key), key.decode("latin-1")]


def assert_no_key(text: str, key: bytes = KEY) -> None:
    for form in key_forms(key):
        assert not form or form not in text


def frame_timestamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


def heartbeat(codec: MavCodec) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(2, 12, 0, 0, 4))


# -- SigningConfig -------------------------------------------------------------------------


def test_repr_and_str_hide_the_key(tmp_path: Path) -> None:
    cfg = SigningConfig(key=KEY, link_id=3, timestamp_file=tmp_path / "ts")
    assert_no_key(repr(cfg))
    assert_no_key(str(cfg))
    assert "link_id=3" in repr(cfg)


@pytest.mark.parametrize("key", [KEY[:31], KEY + b"\x00", KEY.hex().encode(), b""])
def test_bad_key_length_error_does_not_echo_key(key: bytes) -> None:
    with pytest.raises(ConfigError) as err:
        SigningConfig(key=key)
    assert "32 bytes" in str(err.value) and "\n" not in str(err.value)
    assert_no_key(str(err.value), key)
    assert_no_key(repr(err.value), key)


def test_link_id_range_checked() -> None:
    with pytest.raises(ConfigError, match="link_id"):
        SigningConfig(key=KEY, link_id=256)


def test_timestamp_file_coerced_to_path(tmp_path: Path) -> None:
    cfg = SigningConfig(key=KEY, timestamp_file=str(tmp_path / "ts"))  # type: ignore[arg-type]
    assert isinstance(cfg.timestamp_file, Path)


# -- key files -----------------------------------------------------------------------------


def test_hex_key_file_with_whitespace(tmp_path: Path) -> None:
    p = tmp_path / "key.hex"
    h = KEY.hex()
    p.write_text(f"  {h[:32]}\n\t{h[32:]}  \n")
    assert load_key_file(p) == KEY


def test_raw_key_file(tmp_path: Path) -> None:
    p = tmp_path / "key.bin"
    p.write_bytes(KEY)
    os.chmod(p, 0o600)
    assert load_key_file(p) == KEY


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (KEY[:31], "31 bytes"),
        (KEY + b"\n", "33 bytes"),
        (KEY.hex()[:-2].encode(), "62 bytes"),
        (("zz" + KEY.hex()[2:]).encode(), "non-hex"),
        (b"", "0 bytes"),
    ],
)
def test_bad_key_file_is_one_line_config_error(tmp_path: Path, content: bytes, words: str) -> None:
    p = tmp_path / "bad.key"
    p.write_bytes(content)
    with pytest.raises(ConfigError) as err:
        load_key_file(p)
    msg = str(err.value)
    assert "\n" not in msg and str(p) in msg and words in msg and "64 hex" in msg
    assert_no_key(msg)
    if content:
        assert content.decode("latin-1").strip() not in msg


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_key_file(tmp_path / "absent")


# -- timestamps ----------------------------------------------------------------------------


def test_signing_epoch() -> None:
    assert unix_us_to_signing_ts(SIGNING_EPOCH_UNIX_US) == 0
    assert unix_us_to_signing_ts(SIGNING_EPOCH_UNIX_US + 1_000_000) == 100_000
    assert unix_us_to_signing_ts(0) == 0  # a board without RTC boots in 1970


def test_outgoing_timestamps_strictly_increase_with_a_frozen_clock() -> None:
    codec = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=KEY), now_us=FakeClock())
    stamps = [frame_timestamp(heartbeat(codec)) for _ in range(5)]
    assert stamps == sorted(set(stamps)) and stamps[0] == unix_us_to_signing_ts(T0_US)


def test_timestamp_persists_across_restart_with_clock_behind(tmp_path: Path) -> None:
    ts_file = tmp_path / "signing.ts"
    cfg = SigningConfig(key=KEY, timestamp_file=ts_file)
    with MavCodec(system_id=1, component_id=1, signing=cfg, now_us=FakeClock(T0_US)) as first:
        last = max(frame_timestamp(heartbeat(first)) for _ in range(100))
    saved = int(ts_file.read_text())
    assert saved > last
    # The restarted process's clock is an hour behind (e.g. no RTC): it must still go forward.
    second = MavCodec(system_id=1, component_id=1, signing=cfg, now_us=FakeClock(T0_US - 60 * MINUTE_US))
    assert frame_timestamp(heartbeat(second)) > saved
    # And a receiver that saw the first process does not see the second as a replay.
    rx = MavCodec(system_id=255, component_id=190, signing=SigningConfig(key=KEY), now_us=FakeClock(T0_US))
    restarted = MavCodec(system_id=9, component_id=1, signing=cfg, now_us=FakeClock(T0_US - 60 * MINUTE_US))
    assert len(rx.decode(heartbeat(restarted))) == 1


def test_clock_ahead_of_saved_value_wins(tmp_path: Path) -> None:
    ts_file = tmp_path / "signing.ts"
    ts_file.write_text("5\n")
    state = SigningState(SigningConfig(key=KEY, timestamp_file=ts_file), T0_US)
    assert state.timestamp == unix_us_to_signing_ts(T0_US)


def test_saved_at_least_once_a_minute(tmp_path: Path) -> None:
    ts_file = tmp_path / "signing.ts"
    clock = FakeClock()
    codec = MavCodec(system_id=1, component_id=1, signing=SigningConfig(key=KEY, timestamp_file=ts_file), now_us=clock)
    at_start = int(ts_file.read_text())  # written at construction
    clock.t_us += 30_000_000
    heartbeat(codec)
    assert int(ts_file.read_text()) == at_start  # not yet a minute
    clock.t_us += 31_000_000
    heartbeat(codec)
    assert int(ts_file.read_text()) == codec.signing_timestamp
    assert int(ts_file.read_text()) > at_start
    clock.t_us += MINUTE_US
    codec.decode(b"")  # decoding alone also saves on schedule
    assert int(ts_file.read_text()) == unix_us_to_signing_ts(clock.t_us)
    assert [p.name for p in tmp_path.iterdir()] == ["signing.ts"]  # no temp file left behind


@pytest.mark.parametrize("content", ["not a number", "-4", str(1 << 48), ""])
def test_corrupt_timestamp_file_is_config_error(tmp_path: Path, content: str) -> None:
    ts_file = tmp_path / "signing.ts"
    ts_file.write_text(content)
    with pytest.raises(ConfigError) as err:
        SigningState(SigningConfig(key=KEY, timestamp_file=ts_file), T0_US)
    assert str(ts_file) in str(err.value) and "\n" not in str(err.value)


def test_failed_final_save_raises_signing_error(tmp_path: Path) -> None:
    ts_dir = tmp_path / "gone"
    ts_dir.mkdir()
    state = SigningState(SigningConfig(key=KEY, timestamp_file=ts_dir / "ts"), T0_US)
    (ts_dir / "ts").unlink()
    ts_dir.rmdir()
    assert state.maybe_save(T0_US + 2 * MINUTE_US) is False and state.save_failures == 1
    with pytest.raises(SigningError) as err:
        state.close(T0_US + 3 * MINUTE_US)
    assert_no_key(str(err.value))


def test_a_key_file_gives_each_process_its_own_timestamp_file(tmp_path: Path) -> None:
    """The vehicle and the ground station read the same key file the same way; their signing
    timestamps persist beside it in files of their own."""
    from ftc_common.mavlink.signing import signing_for_key_file
    key_file = tmp_path / "fleet.key"
    key_file.write_text(bytes(range(32)).hex())
    veh = signing_for_key_file(key_file, link_id=0, timestamp_suffix="ts", require_signed=False)
    gcs = signing_for_key_file(key_file, link_id=1, timestamp_suffix="gcs.ts")
    assert veh.key == gcs.key == bytes(range(32))
    assert veh.timestamp_file == tmp_path / "fleet.key.ts"
    assert gcs.timestamp_file == tmp_path / "fleet.key.gcs.ts"
    assert (veh.require_signed, gcs.require_signed) == (False, True)
    assert veh.sign_outgoing and gcs.sign_outgoing and (veh.link_id, gcs.link_id) == (0, 1)
    other = signing_for_key_file(key_file, link_id=0, timestamp_suffix="ts",
                                 timestamp_file=tmp_path / "elsewhere.ts")
    assert other.timestamp_file == tmp_path / "elsewhere.ts"


# -- the periodic save, off the link's thread --------------------------------------------------

def _blocking_writes(monkeypatch: pytest.MonkeyPatch) -> tuple[list[str], threading.Event]:
    """Record the thread of every timestamp write and hold each until ``release`` is set."""
    import ftc_common.mavlink.signing as signing_mod
    threads: list[str] = []
    release = threading.Event()
    real = signing_mod._atomic_write_text

    def write(path: Path, text: str) -> None:
        threads.append(threading.current_thread().name)
        if threading.current_thread() is not threading.main_thread():
            assert release.wait(10.0), "the test never released the write"
        real(path, text)

    monkeypatch.setattr(signing_mod, "_atomic_write_text", write)
    return threads, release


def test_a_background_save_never_holds_the_link(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    threads, release = _blocking_writes(monkeypatch)
    ts_file = tmp_path / "signing.ts"
    clock = FakeClock()
    cfg = SigningConfig(key=KEY, timestamp_file=ts_file, save_in_background=True)
    codec = MavCodec(system_id=1, component_id=1, signing=cfg, now_us=clock)
    assert threads == ["MainThread"]          # the first save is the caller's: a start sees it
    at_start = int(ts_file.read_text())
    clock.t_us += MINUTE_US + 1
    heartbeat(codec)                          # falls due: handed over, not written here
    assert ts_file.read_text() == f"{at_start}\n"
    assert threads[1:] in ([], ["signing-timestamp"])   # the writer may have started it
    clock.t_us += 1000
    heartbeat(codec)                          # the link goes on while the write is held
    release.set()
    codec.close()                             # waits for the writer, then saves itself
    assert threads == ["MainThread", "signing-timestamp", "MainThread"]
    assert int(ts_file.read_text()) == codec.signing_timestamp > at_start
    assert [p.name for p in tmp_path.iterdir()] == ["signing.ts"]


def test_a_failed_background_save_is_counted_and_retried_a_minute_later(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    ts_dir = tmp_path / "gone"
    ts_dir.mkdir()
    state = SigningState(SigningConfig(key=KEY, timestamp_file=ts_dir / "ts",
                                       save_in_background=True), T0_US)
    (ts_dir / "ts").unlink()
    ts_dir.rmdir()
    assert state.maybe_save(T0_US + 2 * MINUTE_US) is True       # handed to the writer
    assert state.maybe_save(T0_US + 2 * MINUTE_US + 1) is False  # not again within the minute
    with pytest.raises(SigningError):
        state.close(T0_US + 3 * MINUTE_US)                       # the writer ends first
    assert state.save_failures == 2                              # its write, then the last
    assert "cannot save signing timestamp" in caplog.text


def test_key_file_processes_save_in_the_background(tmp_path: Path) -> None:
    from ftc_common.mavlink.signing import signing_for_key_file
    key_file = tmp_path / "k.key"
    key_file.write_text(KEY.hex())
    key_file.chmod(0o600)
    assert signing_for_key_file(key_file, link_id=0, timestamp_suffix="ts").save_in_background
    assert not SigningConfig(key=KEY).save_in_background
