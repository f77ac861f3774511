"""Monitor: the pure state machine, the table, and the CLI against a live bus on 127.0.0.1."""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from rich.console import Console

from gcs_service.bus.monitor import MonitorState, VehicleView, apply_event, main_monitor, \
    render_table, run_monitor
from gcs_service.bus.zenoh_bus import ZenohBus, ZenohConfig

TIMEOUT_S = 5.0


def alarm(seq: int, event: str = "raise", kind: str = "fault", vehicle: str = "uav1") -> dict:
    return {"schema": "ftc.alarm/1", "vehicle": vehicle, "event": event, "kind": kind,
            "t_s": 10.0 + seq, "statistic": 30.0 - seq, "threshold": 20.0, "channels": [],
            "seq": seq, "units": {"t_s": "s", "statistic": "1", "threshold": "1"}}


def test_fault_raise_then_clear() -> None:
    start = MonitorState()
    raised = apply_event(start, "ftc/uav1/alarm", alarm(1))
    assert start == MonitorState()  # the input is not mutated
    v = raised.vehicles["uav1"]
    assert (v.alarm, v.last_alarm_t_s, v.statistic, v.threshold) == ("FAULT", 11.0, 29.0, 20.0)
    cleared = apply_event(raised, "ftc/uav1/alarm", alarm(2, "clear"))
    assert cleared.vehicles["uav1"].alarm == "clear"
    assert raised.vehicles["uav1"].alarm == "FAULT"
    assert cleared.vehicles["uav1"].missed_alarms == 0


def test_link_alarm_and_status_drive_the_link_column() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/alarm", alarm(1, kind="link"))
    assert (s.vehicles["uav1"].link, s.vehicles["uav1"].alarm) == ("lost", "-")
    s = apply_event(s, "ftc/uav1/alarm", alarm(2, "clear", kind="link"))
    assert s.vehicles["uav1"].link == "ok"
    status = {"schema": "ftc.status/1", "vehicle": "uav1", "t_s": 13.0, "link": "stale",
              "drops": {"stale": 2, "non_finite": 1},
              "zenoh": {"router_connected": False}}
    s = apply_event(s, "ftc/uav1/status", status)
    v = s.vehicles["uav1"]
    assert (v.link, v.drops, v.router_connected) == ("stale", 3, False)


def test_seq_gaps_are_counted_and_old_alarms_ignored() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/alarm", alarm(1))
    s = apply_event(s, "ftc/uav1/alarm", alarm(4, "clear"))
    assert s.vehicles["uav1"].missed_alarms == 2
    replayed = apply_event(s, "ftc/uav1/alarm", alarm(3, "raise"))
    assert replayed.vehicles["uav1"] == s.vehicles["uav1"]


def test_u_add_is_shown() -> None:
    doc = {"schema": "ftc.u_add/1", "vehicle": "uav1", "t_s": 1.0, "values": [0.25, None]}
    assert apply_event(MonitorState(), "ftc/uav1/u_add", doc).vehicles["uav1"].u_add == (0.25,
                                                                                         None)


@pytest.mark.parametrize("key, doc", [
    ("ftc/uav1/alarm", None),                                # undecodable payload
    ("ftc/uav1/alarm", [1, 2]),
    ("ftc/uav2/alarm", alarm(1)),                            # vehicle differs from the key
    ("ftc/uav1/status", alarm(1)),                           # schema differs from the key
    ("ftc/uav1/alarm", {**alarm(1), "event": "maybe"}),
    ("ftc/uav1/alarm", {**alarm(1), "seq": "1"}),
    ("ftc/uav1/u_add", {"schema": "ftc.u_add/1", "vehicle": "uav1", "values": 3}),
    ("uav1", alarm(1)),
])
def test_malformed_documents_are_rejected_not_raised(key: str, doc: object) -> None:
    s = apply_event(MonitorState(), key, doc)
    assert (s.rejected, dict(s.vehicles)) == (1, {})


def test_render_table_shows_every_vehicle() -> None:
    state = MonitorState(vehicles={"uav1": VehicleView(alarm="FAULT", u_add=(0.5, -0.25)),
                                   "uav2": VehicleView(link="ok", router_connected=False)})
    out = io.StringIO()
    Console(file=out, width=140).print(render_table(state))
    text = out.getvalue()
    assert "uav1" in text and "FAULT" in text and "0.5 -0.25" in text
    assert "ok (no router)" in text


@pytest.fixture
def bus() -> Iterator[ZenohBus]:
    with ZenohBus.open(ZenohConfig(adminspace=True), vehicles=["uav1"]) as b:
        yield b


def run_in_thread(target, *args, **kwargs) -> tuple[threading.Thread, list[int]]:
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(target(*args, **kwargs)), daemon=True)
    thread.start()
    return thread, rc


def test_run_monitor_draws_the_table_from_live_documents(bus: ZenohBus) -> None:
    out = io.StringIO()
    cfg = ZenohConfig(listen=(), connect=tuple(bus.local_endpoints()))
    thread, rc = run_in_thread(run_monitor, cfg, duration_s=4 * TIMEOUT_S,
                               console=Console(file=out, width=140), max_documents=2)
    # u_add is the last of the monitor's three subscriptions: once it is matched, all are.
    assert bus.wait_for_subscriber("uav1", "u_add", TIMEOUT_S)
    bus.publish_status("uav1", {"t_s": 1.0, "link": "ok", "drops": 0})
    bus.publish_alarm("uav1", {"event": "raise", "kind": "fault", "t_s": 2.0,
                               "statistic": 42.0, "threshold": 20.0})
    thread.join(4 * TIMEOUT_S)
    assert rc == [0]
    assert "FAULT" in out.getvalue() and "42 / 20" in out.getvalue()


def test_main_monitor_prints_one_json_line_per_document(bus: ZenohBus,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    [endpoint] = bus.local_endpoints()
    thread, rc = run_in_thread(main_monitor, ["--connect", endpoint, "--vehicle", "uav1",
                                              "--json", "--count", "2", "--duration", "20"])
    assert bus.wait_for_subscriber("uav1", "u_add", TIMEOUT_S)
    bus.publish_u_add("uav1", 0.5, [0.1, 0.2])
    bus.publish_alarm("uav1", {"event": "clear", "kind": "link", "t_s": 0.5})
    thread.join(4 * TIMEOUT_S)
    assert rc == [0]
    docs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sorted(d["schema"] for d in docs) == ["ftc.alarm/1", "ftc.u_add/1"]


def test_main_monitor_bad_arguments_exit_2(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main_monitor(["--vehicle", "a/b", "--duration", "0"]) == 2
    assert "--vehicle" in capsys.readouterr().err
    bad = tmp_path / "gcs.toml"
    bad.write_text("[zenoh]\ndecimation = 0\n")
    assert main_monitor(["--config", str(bad), "--duration", "0"]) == 2
    assert f"{bad}: key 'zenoh.decimation'" in capsys.readouterr().err
    assert main_monitor(["--config", str(tmp_path / "absent.toml")]) == 2
