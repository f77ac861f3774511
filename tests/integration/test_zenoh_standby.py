"""The standby group's Zenoh adapter (gcs_service.bus.standby) and the alarm mirror of the bus,
with two real sessions on 127.0.0.1 (port 0, admin space to learn it). Waits are on events
with timeouts; nothing sleeps.
"""

from __future__ import annotations

import queue
from pathlib import Path
from typing import Any

from gcs_service.bus.alarm_log import AlarmLog
from gcs_service.bus.standby import StandbyLink
from gcs_service.bus.zenoh_bus import ZenohBus, ZenohConfig

TIMEOUT_S = 5.0
FAULT = {"event": "raise", "kind": "fault", "t_s": 1.0, "statistic": 9.0, "threshold": 5.0}
CLEAR = {"event": "clear", "kind": "fault", "t_s": 2.0, "statistic": 1.0, "threshold": 5.0}


def _next(q: queue.Queue[Any], test: Any) -> Any:
    while True:
        item = q.get(timeout=TIMEOUT_S)
        if test(item):
            return item


def test_tokens_and_a_late_standby_fills_the_seq_gap_from_the_history(tmp_path: Path) -> None:
    with AlarmLog(tmp_path / "a.jsonl") as log_a, AlarmLog(tmp_path / "b.jsonl") as log_b, \
            ZenohBus.open(ZenohConfig(adminspace=True), service_name="gcs-a",
                          alarm_log=log_a) as a:
        for i in range(3):                    # before the standby exists
            a.publish_alarm("uav1", FAULT if i % 2 == 0 else CLEAR)
        cfg_b = ZenohConfig(listen=(), connect=tuple(a.local_endpoints()))
        tokens: queue.Queue[tuple[str, str, str, bool]] = queue.Queue()
        alarms: queue.Queue[dict[str, Any]] = queue.Queue()
        with ZenohBus.open(cfg_b, service_name="gcs-b", alarm_log=log_b) as b, \
                StandbyLink(b, lambda *t: tokens.put(t), alarms.put) as link_b:
            seen_by_a: queue.Queue[tuple[str, str, str, bool]] = queue.Queue()
            with StandbyLink(a, lambda *t: seen_by_a.put(t), lambda d: None) as link_a:
                link_a.declare_candidate("uav1")
                link_a.declare_owner("uav1")
                assert _next(tokens, lambda t: t[2] == "gcs-a" and t[1] == "owner") == \
                    ("uav1", "owner", "gcs-a", True)
                link_b.declare_candidate("uav1")
                # gcs-b's declarations reach gcs-a in order: once its token is there, so is
                # the alarm subscriber it declared before it, and seq 4 cannot pass it by.
                assert _next(seen_by_a, lambda t: t[2] == "gcs-b") == \
                    ("uav1", "candidate", "gcs-b", True)
                a.publish_alarm("uav1", FAULT)                   # seq 4
                doc = _next(alarms, lambda d: d["seq"] == 4)
                assert b.mirror_alarm(doc) == 3                  # 1..3 missed: not recorded
                assert b.alarm_seq("uav1") == 0
                history = b.fetch_history("uav1", b.alarm_seq("uav1"))
                assert [d["seq"] for d in history] == [1, 2, 3, 4]
                b.mirror_alarms(history, doc)
                assert b.mirror_alarm(doc) == -1                 # a repeat changes nothing
                assert b.raised_alarms("uav1") == {"fault"}
            # gcs-a's tokens vanish with it (here: undeclared; a dead process's session ends).
            gone = {(t[1], t[2]) for t in [_next(tokens, lambda t: not t[3]),
                                           _next(tokens, lambda t: not t[3])]}
            assert gone == {("candidate", "gcs-a"), ("owner", "gcs-a")}
            sent = b.publish_alarm("uav1", CLEAR)
            assert sent["seq"] == 5
        logged = [d["seq"] for d in log_b.replay()]
        assert logged == [1, 2, 3, 4, 5]
        assert [d for d in log_b.replay() if d["seq"] <= 4] == list(log_a.replay())
