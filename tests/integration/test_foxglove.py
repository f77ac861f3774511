"""The Foxglove live view, held to the Foxglove WebSocket protocol by a client written against
it (``tests/foxglove_client.py``): it connects to the server on 127.0.0.1 (port 0), sees one
channel per vehicle and kind advertised with its JSON Schema, subscribes, and receives
well-formed messages on every channel during a lockstep run, each valid against its channel's
schema and stamped with the vehicle's time.

The run is the sans-I/O vehicle and ``GcsProtocol`` in memory, in lockstep (as
``tests/unit/test_protocol.py``), with the vehicle's broadcasts (its fault state) delivered
too; the service's sink feeds the server as ``gcs-service run --foxglove`` does. Waiting is on
the server's own subscription callbacks and on received messages, each with a timeout.
"""

from __future__ import annotations

import json
import threading
from typing import Any

import jsonschema
import pytest
from foxglove_client import SUBPROTOCOL, FoxgloveClient
from pymavlink.dialects.v20 import common as mav  # type: ignore[import-untyped]

from ftc_common.config import VehicleConfig
from ftc_common.mavlink.codec import MavCodec
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from gcs_service.service.mavlink_adapter import GCS_COMPID, GCS_SYSID, VEHICLE_COMPID
from gcs_service.service.protocol import GcsProtocol, GcsSettings
from gcs_service.viz.channels import KINDS, DocumentStream
from gcs_service.viz.live import FoxgloveLive
from gcs_service.viz.sink import ServiceSink
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

foxglove = pytest.importorskip("foxglove")

VEHICLE = ("127.0.0.1", 14560)
TOPICS = {f"/vehicle1/{k}" for k in KINDS}
TIMEOUT_S = 20.0


class Subscriptions(foxglove.ServerListener):  # type: ignore[misc]
    """Counts the server's subscriptions, so that the run goes on only once all are in."""

    def __init__(self) -> None:
        self.topics: set[str] = set()
        self.cond = threading.Condition()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.cond:
            self.topics.add(channel.topic)
            self.cond.notify_all()


class LockstepRun:
    """The vehicle core and the protocol in lockstep, every vehicle frame delivered."""

    def __init__(self, cfg: VehicleConfig, gains: GainSet, sink: ServiceSink) -> None:
        self.v = Vehicle(cfg, gains, VehicleSettings(lockstep=True))
        self.vcodec = MavCodec(system_id=1, component_id=VEHICLE_COMPID)
        self.proto = GcsProtocol(
            cfg,
            gains,
            GcsSettings(vehicles=(VEHICLE,), gamma=(10.0, 10.0), record_frames=True),
            codec=MavCodec(system_id=GCS_SYSID, component_id=GCS_COMPID),
        )
        self.sink = sink

    def _to_vehicle(self, now: float) -> list[tuple[bytes, Any]]:
        sent = self.proto.datagrams_to_send()
        for data, _ in sent:
            for frame in self.vcodec.decode(data):
                self.v.handle(frame, now, VEHICLE)
        return sent

    def run_until(self, t_s: float) -> None:
        v, proto = self.v, self.proto
        while v.t_s < t_s:
            now = v.t_s
            proto.receive_datagram(
                b"".join(self.vcodec.encode_payloads(v.sample_payloads())), VEHICLE, now
            )
            for msg in v.take_notices():  # the fault state, to every peer
                proto.receive_datagram(self.vcodec.encode(msg), VEHICLE, now)
            if v.t_us % 1_000_000 == 0:
                proto.handle_timer(now)  # heartbeat, link watch, status
            sent = self._to_vehicle(now)
            self.sink.consume(proto.events(), sent)
            v.advance()

    def inject_bias(self, actuator: int, offset: float, t0_s: float) -> None:
        for name, value in (
            (f"FLT{actuator + 1}_TYPE", 1.0),
            (f"FLT{actuator + 1}_OFFSET", offset),
            (f"FLT{actuator + 1}_START", t0_s),
        ):
            assert self.v.params.set(name, value) is None
        result, _ = self.v.inject_failure(
            mav.FAILURE_UNIT_SYSTEM_SERVO,
            mav.FAILURE_TYPE_WRONG,
            actuator + 1,
            now_s=self.v.t_s,
        )
        assert result == mav.MAV_RESULT_ACCEPTED


def test_a_foxglove_client_subscribes_and_receives_every_channel_of_a_lockstep_run(
    cfg: VehicleConfig, synth: GainSet
) -> None:
    subs = Subscriptions()
    r = reference(cfg.plant, cfg.scenario.u_ref).tolist()
    with FoxgloveLive(("127.0.0.1", 0), listener=subs) as live:
        run = LockstepRun(
            cfg, synth, ServiceSink(DocumentStream(r, None, live.write, decimation=5))
        )
        run.sink.stream.threshold = float(run.proto.detector.threshold)
        run.proto.handle_timer(0.0)  # the service's first heartbeat
        run._to_vehicle(0.0)
        run.inject_bias(1, 0.5, 3.0)  # onset after the client subscribed
        run.run_until(1.5)  # every channel exists by now
        client = FoxgloveClient("127.0.0.1", live.port, timeout_s=TIMEOUT_S)
        try:
            assert client.protocol == SUBPROTOCOL
            info = client.next_op()
            assert info["op"] == "serverInfo"
            channels = client.wait_for_channels(TOPICS)
            for topic, ch in channels.items():
                assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
                assert ch["schemaName"] == f"ftc.{topic.rsplit('/', 1)[1]}/1"
                jsonschema.Draft202012Validator.check_schema(json.loads(ch["schema"]))
            by_sub = client.subscribe([int(ch["id"]) for ch in channels.values()])
            with subs.cond:
                assert subs.cond.wait_for(lambda: TOPICS <= subs.topics, TIMEOUT_S)
            run.run_until(4.5)  # the fault, its alarm, two statuses
            got: dict[str, list[tuple[int, dict[str, Any]]]] = {}
            while set(got) != TOPICS:
                sid, t_ns, payload = client.next_message()
                ch = client.channels[by_sub[sid]]
                got.setdefault(ch["topic"], []).append((t_ns, json.loads(payload)))
        finally:
            client.close()
    for topic, messages in got.items():
        check = jsonschema.Draft202012Validator(json.loads(channels[topic]["schema"]))
        for t_ns, doc in messages:
            check.validate(doc)
            assert (
                doc["vehicle"] == "vehicle1"
                and doc["schema"] == channels[topic]["schemaName"]
            )
            assert t_ns == round(doc["t_s"] * 1e9)  # the vehicle's time
            assert 1.5 <= doc["t_s"] <= 4.5
    raised = [doc for _, doc in got["/vehicle1/alarm"]]
    assert raised[0]["event"] == "raise" and raised[0]["kind"] == "fault"
    assert 3.0 <= raised[0]["t_s"] < 3.5
    fault = [doc for _, doc in got["/vehicle1/fault"]]
    assert fault[0]["kind"][1] == "bias" and any(f["active"][1] for f in fault)


def test_the_monitor_bridges_the_zenoh_documents_to_foxglove(tmp_path: Any) -> None:
    """``monitor --foxglove``: a Zenoh bus publishes a vehicle's documents; the bridge serves
    each on its channel, the residual with the status' threshold, in the vehicle's time."""
    from ftc_common.mavlink.fault_state import FaultState
    from gcs_service.bus import documents as d
    from gcs_service.bus.zenoh_bus import ZenohBus, ZenohConfig
    from gcs_service.viz.bridge import run_bridge

    subs = Subscriptions()
    urls: list[str] = []
    ready, stop, first = threading.Event(), threading.Event(), threading.Event()
    with ZenohBus.open(ZenohConfig(adminspace=True, decimation=1)) as bus:
        cfg = ZenohConfig(listen=(), connect=tuple(bus.local_endpoints()))
        thread = threading.Thread(
            target=run_bridge,
            args=(cfg, ("127.0.0.1", 0)),
            kwargs={
                "ready": lambda url: (urls.append(url), ready.set()),
                "stop": stop,
                "listener": subs,
                "forwarded": lambda vehicle, kind: first.set(),
            },
            daemon=True,
        )
        thread.start()
        assert ready.wait(TIMEOUT_S)
        assert bus.wait_for_subscriber("uav1", "u_add", TIMEOUT_S)
        status = {"t_s": 1.0, "threshold": 40.0, "units": {"threshold": "1"}}
        bus.publish_status("uav1", status)  # declares the vehicle's channels
        # The client connects once the bridge has declared them (the SDK may miss a
        # subscription to a channel that is being added while the client subscribes).
        assert first.wait(TIMEOUT_S)
        client = FoxgloveClient("127.0.0.1", int(urls[0].rsplit(":", 1)[1]), TIMEOUT_S)
        try:
            channels = client.wait_for_channels({f"/uav1/{k}" for k in KINDS})
            by_sub = client.subscribe([int(ch["id"]) for ch in channels.values()])
            with subs.cond:
                assert subs.cond.wait_for(
                    lambda: len(subs.topics) == len(KINDS), TIMEOUT_S
                ), (sorted(subs.topics), sorted(channels), by_sub)
            bus.publish_status("uav1", {**status, "t_s": 2.0})
            bus.publish_u_add("uav1", 2.004, [0.1, -0.2])
            bus.publish_residual("uav1", 2.004, [0.0, 0.1, 0.2], 3.5)
            bus.publish_sample(
                "uav1", 2.004, [1.0, 2.0, 3.0], [1.5, 2.0, 3.0], [0.3, 0.4], [0.1, -0.2]
            )
            bus.publish_fault(
                "uav1",
                d.fault_doc(
                    "uav1",
                    FaultState(
                        2_000_000,
                        (0.0, 0.5, 0.0),
                        (False, True, False),
                        (0, 1, 0),
                        (-1.0, 1.0, -1.0),
                        (-1.0, -1.0, -1.0),
                    ),
                ),
            )
            bus.publish_alarm(
                "uav1",
                {
                    "event": "raise",
                    "kind": "fault",
                    "t_s": 2.004,
                    "statistic": 50.0,
                    "threshold": 40.0,
                },
            )
            got: dict[str, tuple[int, dict[str, Any]]] = {}
            while len(got) < len(KINDS):
                sid, t_ns, payload = client.next_message()
                got[client.channels[by_sub[sid]]["topic"]] = (t_ns, json.loads(payload))
        finally:
            client.close()
            stop.set()
            thread.join(TIMEOUT_S)
    for name, (t_ns, doc) in got.items():
        if (
            name != "/uav1/status"
        ):  # this test's status is a stub; the run above has real ones
            jsonschema.Draft202012Validator(
                json.loads(channels[name]["schema"])
            ).validate(doc)
        assert t_ns == round(doc["t_s"] * 1e9)
    assert got["/uav1/residual"][1]["threshold"] == 40.0
    assert got["/uav1/error"][1]["values"] == [0.5, 0.0, 0.0]


def test_monitor_foxglove_on_the_command_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``gcs-service monitor --connect EP --foxglove 127.0.0.1:0``: one listening line with the
    server's URL on stdout, the end's counts on stderr; a bad address is one line, status 2."""
    from gcs_service import cli
    from gcs_service.bus.zenoh_bus import ZenohBus, ZenohConfig

    with ZenohBus.open(ZenohConfig(adminspace=True)) as bus:
        ep = bus.local_endpoints()[0]
        argv = [
            "monitor",
            "--connect",
            ep,
            "--foxglove",
            "127.0.0.1:0",
            "--duration",
            "0.5",
        ]
        assert cli.main(argv) == 0
    out, err = capsys.readouterr()
    line = json.loads(out.splitlines()[0])
    assert (
        line["event"] == "listening"
        and line["foxglove"] == f"ws://127.0.0.1:{line['port']}"
    )
    assert line["port"] > 0 and "forwarded 0 documents to Foxglove" in err
    assert cli.main(["monitor", "--foxglove", "127.0.0.1:x"]) == 2
    assert "--foxglove 127.0.0.1:x: expected HOST:PORT" in capsys.readouterr().err
