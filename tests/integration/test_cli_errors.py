"""Bad input gets one line on stderr naming the cause, exit status 2, before any work starts,
from both console programs; and the service's default alarm log is the user's, one per
service name.

The cases that start the service or the vehicle run as processes (their stderr is what a user
sees, logging included), all at once; the others call ``main`` in this process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from gcs_service import cli
from gcs_service.bus.alarm_log import AlarmLog
from support import CONFIG_DIR

PY = sys.executable
RUN = [PY, "-m", "gcs_service.cli", "run", "--vehicle", "udpout://127.0.0.1:9",
       "--listen", "udpin://127.0.0.1:0", "--zenoh-listen", "tcp/127.0.0.1:0"]
TIMEOUT_S = 120
RUN_ARGS = RUN[3:]                           # the same, as cli.main's arguments


def _one_error_line(err: str, prog: str = "gcs-service") -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    return lines[0]


@pytest.fixture()
def regular(tmp_path: Path) -> Path:
    """A regular file, to put a path under."""
    f = tmp_path / "regular"
    f.write_text("")
    return f


def test_processes_refuse_bad_input_in_one_line(tmp_path: Path, regular: Path) -> None:
    key = tmp_path / "key"
    key.write_bytes(b"0123456789")           # the wrong length ...
    key.chmod(0o644)                         # ... and readable by others
    held = tmp_path / "held.jsonl"
    cases = {
        "gamma": ([*RUN, "--gamma", "10,5,3"], "gcs-service", "--gamma '10,5,3': expected 1 or 2"),
        "alarm log is a directory": ([*RUN, "--alarm-log", str(tmp_path)], "gcs-service",
                                     "is a directory"),
        "alarm log under a file": ([*RUN, "--alarm-log", str(regular / "a.jsonl")],
                                   "gcs-service", "regular is not a directory"),
        "alarm log held": ([*RUN, "--alarm-log", str(held)], "gcs-service",
                           "open in another writer"),
        "service key": ([*RUN, "--no-zenoh", "--key-file", str(key)], "gcs-service",
                        "signing key file has 10 bytes"),
        "vehicle key": ([PY, "-m", "sim_vehicle.cli", "--listen", "udpin://127.0.0.1:0",
                         "--key-file", str(key)], "sim-vehicle", "signing key file has 10 bytes"),
    }
    with AlarmLog(held):                     # another service's log, open while they start
        procs = {name: subprocess.Popen(cmd, cwd=tmp_path, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True, start_new_session=True)
                 for name, (cmd, _, _) in cases.items()}
        try:
            results = {name: (p.communicate(timeout=TIMEOUT_S), p.returncode)
                       for name, p in procs.items()}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
    for name, ((out, err), code) in results.items():
        _, prog, cause = cases[name]
        assert code == 2 and out == "", f"{name}: exit {code}, stdout {out!r}, stderr {err!r}"
        assert cause in _one_error_line(err, prog), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["held.jsonl", "key", "regular"]


def test_commands_refuse_bad_input_in_one_line(tmp_path: Path, regular: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (["calibrate", "--runs", "2", "--duration", "5"], "--duration 5: expected at least one"),
        (["calibrate", "--runs", "0"], "--runs 0: expected an integer >= 1"),
        (["synth", "--out", str(regular / "g.toml")], "regular is not a directory"),
        (["synth", "--out", str(tmp_path)], "is a directory, expected a file"),
        (["campaign", str(CONFIG_DIR / "campaigns" / "smoke.toml"), "--out",
          str(regular / "d")], "regular is not a directory"),
        (["reproduce", "--out", str(regular)], "exists and is not a directory"),
        (["demo", "--out", str(tmp_path / "d"), "--duration", "61"], "--duration 61"),
        ([*RUN_ARGS, "--hot-standby", "--no-zenoh"], "--hot-standby needs Zenoh"),
        ([*RUN_ARGS, "--no-zenoh", "--sysid", "0"], "--sysid 0: expected 1..255"),
        ([*RUN_ARGS, "--no-zenoh", "--discovery-ms", "-1"], "--discovery-ms -1: expected"),
        (["run", "--vehicle", "udpout://127.0.0.1:9", "--record", str(regular / "r.mcap")],
         "regular is not a directory"),
        (["run", "--vehicle", "udpout://127.0.0.1:9", "--foxglove", "127.0.0.1:99999"],
         "--foxglove 127.0.0.1:99999: expected HOST:PORT"),
        (["run", "--vehicle", "udpout://127.0.0.1:9", "--foxglove-decimation", "0"],
         "--foxglove-decimation 0: expected an integer >= 1"),
        (["sitl", "--out", "tcp:127.0.0.1:5760"], "--out tcp:127.0.0.1:5760: expected udp:"),
        (["sitl", "--vehicles", "0"], "--vehicles 0: expected 1..32"),
        (["sitl", "--monitor", "--no-zenoh"], "--monitor reads the service's Zenoh"),
        (["export", str(tmp_path), "--csv", str(tmp_path / "csv")], "no recording there"),
    ]
    for argv, cause in cases:
        assert cli.main(argv) == 2, argv
        captured = capsys.readouterr()
        assert cause in _one_error_line(captured.err), argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["regular"]


def test_monitor_names_the_endpoint_at_fault(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["monitor", "--connect", "127.0.0.1:7447"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "got '127.0.0.1:7447'" in err[0] and "('" not in err[0]   # the entry, not a tuple
    assert "tcp/127.0.0.1:7447" in err[0]                          # and the form expected


def _start_service(name: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([*RUN, "--name", name], cwd=cwd, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def test_the_default_alarm_log_is_the_user_s_one_per_service_name(tmp_path: Path) -> None:
    state = Path(os.environ["XDG_STATE_HOME"]) / "ftc-gcs"
    procs = [_start_service(name, tmp_path) for name in ("gcs-a", "gcs-b")]
    try:
        for p, name in zip(procs, ("gcs-a", "gcs-b")):
            assert p.stdout is not None and p.stderr is not None
            line = p.stdout.readline()               # the listening line: both came up
            assert json.loads(line)["event"] == "listening", p.stderr.read()
            assert p.stderr.readline().strip() == (f"gcs-service: alarm log "
                                                   f"{state / f'alarms-{name}.jsonl'}")
        # A third with a name already running is refused in one line, before it starts.
        third = _start_service("gcs-a", tmp_path)
        out, err = third.communicate(timeout=TIMEOUT_S)
        assert third.returncode == 2 and out == ""
        assert "open in another writer" in _one_error_line(err)
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.communicate(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    assert all(p.returncode == 0 for p in procs)
    assert sorted(f.name for f in state.iterdir()) == ["alarms-gcs-a.jsonl", "alarms-gcs-b.jsonl"]
    assert list(tmp_path.iterdir()) == []           # nothing in the working directory
