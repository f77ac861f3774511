"""Monitor: the pure state machine, the keys, the table, and the CLI against a live bus on
127.0.0.1 (port 0, the admin space on to learn it; waits on events with timeouts)."""

from __future__ import annotations

import io
import json
import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from rich.console import Console

from gcs_service.bus.monitor import (Command, MonitorState, VehicleView, apply_event,
                                     apply_liveliness, main_monitor, on_key, render_table,
                                     run_monitor, vehicle_state)
from gcs_service.bus.zenoh_bus import ControlRequest, ZenohBus, ZenohConfig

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


def status(**fields: object) -> dict:
    return {"schema": "ftc.status/1", "vehicle": "uav1", "t_s": 13.0, "link_up": True,
            "link_alarm": False, "fault_alarm": False, "threshold": 5.5, "ftc_enabled": True,
            "gamma": [10.0, 10.0], "acknowledged": [],
            "mavlink_drops": {"accepted": 900, "crc": 2, "bad_signature": 1},
            "zenoh": {"mode": "peer", "router_connected": False, "routers": 0, "peers": 1,
                      "service": "gcs"}, **fields}


def test_link_alarm_and_status_drive_the_link_column() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/alarm", alarm(1, kind="link"))
    assert (s.vehicles["uav1"].link, s.vehicles["uav1"].alarm) == ("lost", "-")
    s = apply_event(s, "ftc/uav1/alarm", alarm(2, "clear", kind="link"))
    assert s.vehicles["uav1"].link == "ok"
    s = apply_event(s, "ftc/uav1/status", status(link_up=False, link_alarm=True))
    v = s.vehicles["uav1"]
    assert (v.link, v.drops, v.router_connected, v.service) == ("lost", 3, False, "gcs")
    assert (v.threshold, v.ftc_enabled, v.gamma) == (5.5, True, (10.0, 10.0))
    s = apply_event(s, "ftc/uav1/status", status(fault_alarm=True))
    assert (s.vehicles["uav1"].link, s.vehicles["uav1"].alarm) == ("ok", "FAULT")


def test_the_statistic_follows_the_residual_stream_against_the_threshold() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/status", status())
    for stat in (1.25, 7.5):
        s = apply_event(s, "ftc/uav1/residual", {
            "schema": "ftc.residual/1", "vehicle": "uav1", "t_s": 14.0, "channels": ["Vh"],
            "values": [0.01], "statistic": stat, "units": {"t_s": "s", "values": ["m/s"]}})
        assert (s.vehicles["uav1"].statistic, s.vehicles["uav1"].threshold) == (stat, 5.5)


def test_seq_gaps_are_counted_and_old_alarms_ignored() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/alarm", alarm(1))
    s = apply_event(s, "ftc/uav1/alarm", alarm(4, "clear"))
    assert s.vehicles["uav1"].missed_alarms == 2
    replayed = apply_event(s, "ftc/uav1/alarm", alarm(3, "raise"))
    assert replayed.vehicles["uav1"] == s.vehicles["uav1"]


def test_u_add_is_shown_with_its_channel_names_and_units() -> None:
    doc = {"schema": "ftc.u_add/1", "vehicle": "uav1", "t_s": 1.0, "values": [0.25, None],
           "channels": ["delta_c", "delta_l"], "units": {"t_s": "s", "values": ["1", "1"]}}
    state = apply_event(MonitorState(), "ftc/uav1/u_add", doc)
    v = state.vehicles["uav1"]
    assert (v.u_add, v.u_channels, v.u_units) == ((0.25, None), ("delta_c", "delta_l"),
                                                  ("1", "1"))
    out = io.StringIO()
    Console(file=out, width=220).print(render_table(state))
    assert "delta_c 0.25 [1]  delta_l - [1]" in out.getvalue()


def test_age_stale_and_service_gone() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/status", status(), now_s=100.0)
    v = s.vehicles["uav1"]
    assert v.last_seen_s == 100.0 and s.selected == "uav1"
    assert vehicle_state(v, None, 102.0) == "live"
    assert vehicle_state(v, None, 103.5) == "stale"            # 3 s without a document
    s = apply_liveliness(s, "ftc/service/gcs", True)
    assert vehicle_state(v, s.services, 101.0) == "live"
    s = apply_liveliness(s, "ftc/service/gcs", False)
    assert s.services == frozenset()
    assert vehicle_state(v, s.services, 101.0) == "service gone"
    out = io.StringIO()
    Console(file=out, width=220).print(render_table(s, 101.25))
    text = out.getvalue()
    assert "service gone" in text and "1.2" in text and "no service alive" in text


def test_operator_documents_update_the_row_and_say_what_happened() -> None:
    s = apply_event(MonitorState(), "ftc/uav1/status", status())
    op = {"schema": "ftc.operator/1", "vehicle": "uav1", "t_s": 13.5, "action": "ftc",
          "parameters": {"enabled": "false"}, "accepted": True, "reason": None,
          "ftc_enabled": False, "gamma": [10.0, 10.0], "acknowledged": [], "pending": False,
          "units": {"t_s": "s", "gamma": "1"}}
    s = apply_event(s, "ftc/uav1/operator", op)
    assert s.vehicles["uav1"].ftc_enabled is False and s.message == "uav1: FTC off"
    s = apply_event(s, "ftc/uav1/operator", {**op, "action": "gamma", "accepted": False,
                                             "reason": "Gamma [5, 5]: not covered"})
    assert s.message == "uav1: gamma refused: Gamma [5, 5]: not covered"
    s = apply_event(s, "ftc/uav1/operator", {**op, "action": "ack", "acknowledged": ["fault"]})
    assert s.vehicles["uav1"].acknowledged == ("fault",)
    s = apply_event(s, "ftc/uav1/alarm", alarm(1, "clear"))
    assert s.vehicles["uav1"].acknowledged == ()                # the acknowledged alarm ended


def test_keys_select_a_vehicle_and_make_operator_requests() -> None:
    s = MonitorState()
    assert on_key(s, "f") == (MonitorState(message="no vehicle to act on yet"), None)
    s = apply_event(s, "ftc/uav1/status", status())
    s = apply_event(s, "ftc/uav2/status", {**status(), "vehicle": "uav2"})
    assert s.selected == "uav1"
    s, cmd = on_key(s, "f")
    assert cmd == Command("uav1", "ftc", {"enabled": "false"})
    assert cmd.selector("ftc") == "ftc/uav1/control/ftc?enabled=false"
    s, _ = on_key(s, "j")
    assert s.selected == "uav2"
    s, cmd = on_key(s, "a")
    assert cmd == Command("uav2", "ack", {}) and cmd.selector("ftc") == "ftc/uav2/control/ack"
    s2, cmd = on_key(s, "g")
    assert cmd is None and s2.message == "uav2: no certified Gamma known"
    s = apply_event(s, "ftc/uav2/gains", {"schema": "ftc.gains/1", "vehicle": "uav2",
                                          "certified_gamma": [[1.0, 1.0], [10.0, 10.0]]})
    assert on_key(s, "g")[1] == Command("uav2", "gamma", {"value": "1,1"})   # after 10, 10
    s, _ = on_key(s, "up")
    assert s.selected == "uav1" and on_key(s, "2")[0].selected == "uav2"
    assert on_key(s, "x") == (s, None)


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


def test_render_table_shows_every_vehicle_and_every_unit() -> None:
    state = MonitorState(vehicles={"uav1": VehicleView(alarm="FAULT", u_add=(0.5, -0.25),
                                                       u_channels=("a", "b"), u_units=("s", "1"),
                                                       acknowledged=("fault",)),
                                   "uav2": VehicleView(link="ok", router_connected=False)})
    out = io.StringIO()
    Console(file=out, width=220).print(render_table(state))
    text = out.getvalue()
    assert "uav1" in text and "FAULT (ack fault)" in text and "a 0.5 [s]  b -0.25 [1]" in text
    assert "ok (no router)" in text
    # Units in brackets are text, not rich markup ("[s]" used to vanish from the header).
    assert "last alarm t [s]" in text and "age [s]" in text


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
    # operator is the last of the monitor's subscriptions: once it is matched, all are.
    assert bus.wait_for_subscriber("uav1", "operator", TIMEOUT_S)
    bus.publish_status("uav1", {"t_s": 1.0, "link_up": True, "threshold": 20.0})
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
    assert bus.wait_for_subscriber("uav1", "operator", TIMEOUT_S)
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
    assert main_monitor(["--zenoh-config", str(bad), "--duration", "0"]) == 2
    assert capsys.readouterr().err == (f"gcs-service monitor: {bad}: key 'zenoh.decimation': "
                                       "expected an integer >= 1, got 0\n")
    assert main_monitor(["--zenoh-config", str(tmp_path / "absent.toml")]) == 2
    assert main_monitor(["--set-ftc", "off"]) == 2
    assert "need one --vehicle NAME" in capsys.readouterr().err
    assert main_monitor(["--vehicle", "uav1", "--set-gamma", "ten"]) == 2
    assert "--set-gamma 'ten'" in capsys.readouterr().err


def test_the_old_config_option_still_works_with_a_deprecation_warning(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "gcs.toml"
    bad.write_text("[zenoh]\ndecimation = 0\n")
    assert main_monitor(["--config", str(bad), "--duration", "0"]) == 2
    first, second = capsys.readouterr().err.splitlines()
    assert first == ("gcs-service monitor: --config is deprecated, use --zenoh-config "
                     "(--config will be removed in the next release)")
    assert f"{bad}: key 'zenoh.decimation'" in second


def test_an_unreachable_endpoint_is_warned_about(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as hold:             # bound, not listening: connecting is refused
        hold.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{hold.getsockname()[1]}"
        out = io.StringIO()
        assert run_monitor(ZenohConfig(listen=(), connect=(endpoint,)), duration_s=0.0,
                           console=Console(file=out, width=220)) == 0
        assert capsys.readouterr().err == (
            f"gcs-service monitor: warning: not connected to {endpoint}: connection refused "
            "(nothing listens there) (zenoh keeps trying)\n")
        assert main_monitor(["--mode", "client", "--connect", endpoint, "--duration", "0"]) == 1
        assert capsys.readouterr().err == (
            f"gcs-service monitor: cannot open zenoh session (mode client): unreachable: "
            f"{endpoint}: connection refused (nothing listens there)\n")


@pytest.fixture
def control_bus() -> Iterator[tuple[ZenohBus, list[ControlRequest]]]:
    """A bus whose operator requests are answered by a stand-in for the service: FTC can be
    switched, Gamma only to 1 or 10."""
    requests: list[ControlRequest] = []
    holder: list[ZenohBus] = []
    enabled = [True]

    def handler(req: ControlRequest) -> None:
        requests.append(req)
        ok = req.action != "gamma" or req.gamma in ((1.0, 1.0), (10.0, 10.0))
        if req.action == "ftc" and ok:
            enabled[0] = bool(req.enabled)
        holder[0].answer_control(req, {"accepted": ok, "reason": None if ok else "not certified",
                                       "ftc_enabled": enabled[0], "gamma": [10.0, 10.0]})

    with ZenohBus.open(ZenohConfig(adminspace=True), vehicles=["uav1"],
                       control_handler=handler) as b:
        holder.append(b)
        yield b, requests


def test_one_operator_request_from_the_command_line(control_bus, capsys) -> None:
    bus, requests = control_bus
    [endpoint] = bus.local_endpoints()
    assert main_monitor(["--connect", endpoint, "--vehicle", "uav1", "--set-ftc", "off"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["schema"], doc["accepted"], doc["ftc_enabled"]) == ("ftc.operator/1", True, False)
    assert main_monitor(["--connect", endpoint, "--vehicle", "uav1", "--set-gamma", "5"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["accepted"] is False
    assert captured.err == "gcs-service monitor: gamma on uav1 refused: not certified\n"
    assert [(r.action, r.enabled, r.gamma) for r in requests] == [("ftc", False, None),
                                                                  ("gamma", None, (5.0,))]


def test_keys_in_the_live_monitor_send_the_operator_request(control_bus) -> None:
    """The f key switches FTC off for the selected vehicle; the answer shows in the state."""
    bus, requests = control_bus
    keys: queue.Queue[str] = queue.Queue()
    states: list[MonitorState] = []

    def on_state(state: MonitorState) -> None:
        states.append(state)
        v = state.vehicles.get("uav1")
        if v is not None and v.ftc_enabled is True and "f" not in pressed:
            pressed.append("f")                       # the first status is in: act on it
            keys.put("f")
        if v is not None and v.ftc_enabled is False:
            keys.put("q")

    pressed: list[str] = []

    cfg = ZenohConfig(listen=(), connect=tuple(bus.local_endpoints()))
    thread, rc = run_in_thread(run_monitor, cfg, duration_s=4 * TIMEOUT_S,
                               console=Console(file=io.StringIO(), width=220), keys=keys,
                               on_state=on_state)
    assert bus.wait_for_subscriber("uav1", "operator", TIMEOUT_S)
    bus.publish_status("uav1", {"t_s": 1.0, "link_up": True, "ftc_enabled": True})
    thread.join(4 * TIMEOUT_S)
    assert rc == [0]
    assert [(r.vehicle, r.action, r.enabled) for r in requests] == [("uav1", "ftc", False)]
    assert states[-1].message == "uav1: FTC off"


def test_the_link_delay_and_its_alarm_are_shown() -> None:
    """A delay beyond the margin is a link alarm of its own: the link column says why (the
    telemetry still arrives), the delay column what was measured."""
    raised = {**alarm(1, kind="link"), "reason": "delay_beyond_margin",
              "detail": "delay 320 ms (80 samples) beyond the certified margin 300 ms"}
    s = apply_event(MonitorState(), "ftc/uav1/alarm", raised)
    assert s.vehicles["uav1"].link.startswith("delay: delay 320 ms")
    s = apply_event(s, "ftc/uav1/status", status(
        delay_ms=100.0, jitter_ms=1.5, delay_max_ms=104.0, delay_margin_ms=300.0,
        predicting=True, loss_down=0.01, loss_up=0.02, vehicle_rejected=3, vehicle_stale=1,
        monitor_only="delay 320 ms beyond the certified margin 300 ms"))
    v = s.vehicles["uav1"]
    assert v.delay == ("100 ms ±1.5 (max 104, margin 300) pred, loss 1%/2%, "
                       "refused 3 (stale 1)")
    out = io.StringIO()
    Console(file=out, width=400).print(render_table(s))
    assert "monitor only" in out.getvalue() and "margin 300" in out.getvalue()
    cleared = {**alarm(2, "clear", kind="link"), "reason": "delay_beyond_margin"}
    assert apply_event(s, "ftc/uav1/alarm", cleared).vehicles["uav1"].link == "ok"
    # The predictor's law, where the status names it.
    s = apply_event(s, "ftc/uav1/status", status(
        delay_ms=100.0, jitter_ms=1.5, delay_max_ms=104.0, delay_margin_ms=300.0,
        predicting=True, predictor_law="held"))
    assert s.vehicles["uav1"].delay == "100 ms ±1.5 (max 104, margin 300) pred held"
