"""Hot standby with real processes on 127.0.0.1: a lockstep ``sim-vehicle``, an owner and a
standby ``gcs-service run --hot-standby``; the owner is killed with SIGKILL once its fault alarm
is out, in the middle of the fault window.

Ports are the OS's; waits are on events (the listening lines, documents seen on Zenoh, the
vehicle's exit) with timeouts. The verdicts do not depend on timing: lockstep makes the
vehicle wait for the corrections, whoever sends them.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from pathlib import Path

from gcs_service.runs.standby import OWNER, STANDBY, StandbySpec, run_standby

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "vtol.toml")
SYNTH = str(ROOT / "config" / "gains" / "synth.toml")


def test_kill_9_of_the_owner_the_standby_takes_over_and_alarm_seq_goes_on(
        tmp_path: Path) -> None:
    spec = StandbySpec(config=CONFIG, gains=SYNTH, out_dir=tmp_path, realtime=False,
                       duration_s=8.0, fault=(2, 0.5, 3.0, 5.0), kill_at_s=None,
                       kill_after_fault_alarm=True, discovery_ms=200.0)
    r = asyncio.run(run_standby(spec))
    owner, standby = OWNER[1], STANDBY[1]
    assert r.kill_wall_us is not None

    # Corrections: the owner's until the kill, then the standby's (one socket, in order).
    senders = [s for _, s, _ in r.corrections]
    assert set(senders) == {owner, standby}
    last_owner = max(i for i, s in enumerate(senders) if s == owner)
    first_standby = senders.index(standby)
    assert last_owner < first_standby
    # At most the sample in flight at the kill is answered twice (the owner answered it, the
    # standby handled it after its claim); the vehicle's rule takes the first only.
    by_sample = Counter(t for _, _, t in r.corrections)
    assert sum(n > 1 for n in by_sample.values()) <= 1 and max(by_sample.values()) <= 2
    # ... and until the end of the run: the vehicle handed control over once, to gcs-b.
    assert len(r.switches) == 1 and r.switches[0][1].startswith(f"control: GCS {standby}/")
    assert r.corrections[-1][1] == standby and r.t[-1] >= spec.duration_s - 0.01

    # The alarm stream: the owner's, up to its fault raise, then the standby's, seq 1, 2,
    # 3... with no gap and no duplicate, as seen on Zenoh and as logged by the standby (which
    # mirrored the owner's part).
    alarms = r.alarms()
    seqs = [d["seq"] for d in alarms]
    assert seqs == list(range(1, len(seqs) + 1)), alarms
    assert [d["event"] for d in alarms if d["kind"] == "link"][-1] == "raise"   # the end
    logged = [d for d in r.logs[STANDBY[0]] if d.get("schema") == "ftc.alarm/1"]
    assert [d["seq"] for d in logged] == list(range(1, len(logged) + 1))
    assert logged[:len(alarms)] == alarms        # the tap stopped after the final link raise
    # The fault ended after the takeover: its clear came from the standby, and the stream
    # ends in the true state (no fault raised at the end of the run).
    faults = [d["event"] for d in logged if d["kind"] == "fault"]
    assert faults[0] == "raise" and faults[-1] == "clear"
    # After the kill only the standby publishes the vehicle's status (the last one: after
    # the end of the run, with the link lost).
    status_by = [d["zenoh"]["service"] for t_us, key, d in r.docs
                 if key.endswith("/status") and t_us > r.kill_wall_us + 100_000]
    assert status_by and set(status_by) == {STANDBY[0]}
