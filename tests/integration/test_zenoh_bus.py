"""ZenohBus and ZenohConfig against real zenoh sessions on 127.0.0.1.

Ports: every listener uses port 0 and the admin space, so zenoh reports the port it bound
(``local_endpoints`` / ``session_locators``). Synchronisation waits on events with timeouts:
``wait_for_subscriber`` (a matching listener) before publishing, ``threading.Event`` on receipt.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from ftc_common.errors import ConfigError
from gcs_service.bus.alarm_log import AlarmLog
from gcs_service.bus.monitor import Command, send_command
from gcs_service.bus.zenoh_bus import (ControlRequest, ZenohBus, ZenohBusError, ZenohConfig,
                                       query_alarm_history, session_locators, wait_for_queryable)

TIMEOUT_S = 5.0
GAINS = {"Kx": [[-1.0, 0.5, 0.0, 2.0], [0.1, -0.2, 0.3, 0.0]], "certificate": {"stable": True}}
FAULT = {"event": "raise", "kind": "fault", "t_s": 12.5, "statistic": 31.2, "threshold": 20.0,
         "channels": ["e_y0", "e_y2"]}


class Inbox:
    """Collects samples from a zenoh callback; ``wait(n)`` blocks until n have arrived."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, str, Any]] = []
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.samples.append((str(sample.key_expr), str(sample.encoding),
                                 json.loads(sample.payload.to_bytes())))
            self._cond.notify_all()

    def wait(self, n: int) -> list[tuple[str, str, Any]]:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.samples) >= n, TIMEOUT_S), self.samples
            return list(self.samples)


def gains_provider(vehicle: str) -> dict[str, Any] | None:
    return GAINS if vehicle.startswith("uav") else None


@pytest.fixture
def bus(tmp_path: Path) -> Iterator[ZenohBus]:
    with AlarmLog(tmp_path / "alarms.jsonl") as log, \
            ZenohBus.open(ZenohConfig(adminspace=True, decimation=2), alarm_log=log,
                          gains_provider=gains_provider, vehicles=["uav1"]) as b:
        yield b


@pytest.fixture
def peer(bus: ZenohBus) -> Iterator[zenoh.Session]:
    """A second session that connects to the bus and listens nowhere."""
    cfg = ZenohConfig(listen=(), connect=tuple(bus.local_endpoints()))
    with zenoh.open(cfg.to_zenoh_config()) as session:
        yield session


def replies(session: zenoh.Session, selector: str) -> list[Any]:
    """Every reply to ``selector``, once ``session`` knows a queryable for it (a session that
    has just connected may not yet: its query would reach nobody)."""
    wait_for_queryable(session, selector, TIMEOUT_S)
    out = []
    for reply in session.get(selector, timeout=TIMEOUT_S):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), json.loads(reply.ok.payload.to_bytes())))
        elif reply.err is not None:
            out.append(("error", reply.err.payload.to_string()))
    return out


# -- configuration -------------------------------------------------------------------------------

def test_defaults_listen_on_loopback_only_with_scouting_off() -> None:
    generated = json.loads(str(ZenohConfig().to_zenoh_config()))
    assert generated["mode"] == "peer"
    assert generated["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert generated["connect"]["endpoints"] == []
    assert generated["scouting"]["multicast"]["enabled"] is False
    assert generated["scouting"]["gossip"]["enabled"] is False
    assert generated["adminspace"]["enabled"] is False
    assert generated["transport"]["auth"]["usrpwd"]["user"] is None


@pytest.mark.parametrize("key, value", [
    ("mode", "bogus"), ("listen", "tcp/127.0.0.1:0"), ("listen", [7447]), ("connect", ["tcp"]),
    ("multicast_scouting", "no"), ("gossip", 1), ("key_prefix", "ftc/*"), ("key_prefix", ""),
    ("decimation", 0), ("decimation", True), ("decimation", 2.5), ("tls_root_ca", "/nonexistent"),
    ("acl_file", 3), ("user", ""), ("colour", "blue"),
])
def test_bad_value_names_source_and_key(key: str, value: Any) -> None:
    with pytest.raises(ConfigError) as err:
        ZenohConfig.from_mapping({key: value}, source="gcs.toml")
    assert str(err.value).startswith(f"gcs.toml: key 'zenoh.{key}':")


def test_inconsistent_settings_name_the_missing_key(tmp_path: Path) -> None:
    pem = tmp_path / "cert.pem"
    pem.write_text("-")
    cases: list[tuple[dict[str, Any], str]] = [
        ({"mode": "client"}, "connect"), ({"user": "gcs"}, "password_file"),
        ({"tls_cert": str(pem)}, "tls_key"), ({"listen": ["tls/127.0.0.1:0"]}, "tls_cert")]
    for table, key in cases:
        with pytest.raises(ConfigError, match=f"^x.toml: key 'zenoh.{key}':"):
            ZenohConfig.from_mapping(table, source="x.toml")


def test_password_is_read_from_file_and_kept_out_of_the_dataclass(tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    pw.chmod(0o600)
    cfg = ZenohConfig.from_mapping({"user": "gcs", "password_file": str(pw)}, source="x.toml")
    assert "s3cret" not in repr(cfg)
    # get_json returns JSON text, not an object.
    usrpwd = json.loads(cfg.to_zenoh_config().get_json("transport/auth/usrpwd"))
    assert (usrpwd["user"], usrpwd["password"]) == ("gcs", "s3cret")
    pw.write_text("\n")
    with pytest.raises(ConfigError, match="'zenoh.password_file': .* is empty"):
        cfg.to_zenoh_config()


def test_tls_and_acl_keys(tmp_path: Path) -> None:
    files = {}
    for name in ("ca", "cert", "key"):
        files[name] = tmp_path / f"{name}.pem"
        files[name].write_text("-")  # zenoh reads them only when a tls link is opened
    acl = tmp_path / "acl.json5"
    acl.write_text('{ enabled: true, default_permission: "deny", // comments are fine\n'
                   '  rules: [], subjects: [], policies: [] }')
    cfg = ZenohConfig(tls_root_ca=str(files["ca"]), tls_cert=str(files["cert"]),
                      tls_key=str(files["key"]), mtls=True, acl_file=str(acl),
                      listen=("tls/127.0.0.1:0",))
    generated = json.loads(str(cfg.to_zenoh_config()))
    tls = generated["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == str(files["ca"])
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(files["cert"])
    assert tls["listen_private_key"] == tls["connect_private_key"] == str(files["key"])
    assert tls["enable_mtls"] is True
    assert generated["access_control"]["enabled"] is True
    acl.write_text("{ enabled: true, nonsense: 1 }")
    with pytest.raises(ConfigError, match="'zenoh.acl_file': rejected by zenoh") as err:
        cfg.to_zenoh_config()
    assert ".rs:" not in str(err.value) and "\n" not in str(err.value)


# -- publication and queries on a peer-to-peer pair ----------------------------------------------

def test_alarm_reaches_a_second_session_as_json_with_schema(bus: ZenohBus,
                                                             peer: zenoh.Session) -> None:
    inbox = Inbox()
    with peer.declare_subscriber("ftc/*/alarm", inbox):
        assert bus.wait_for_subscriber("uav1", "alarm", TIMEOUT_S)
        sent = bus.publish_alarm("uav1", FAULT)
        [(key, encoding, doc)] = inbox.wait(1)
    assert (key, encoding) == ("ftc/uav1/alarm", "application/json")
    assert doc == sent
    assert doc["schema"] == "ftc.alarm/1" and doc["seq"] == 1 and doc["event"] == "raise"
    assert doc["units"] == {"t_s": "s", "statistic": "1", "threshold": "1"}
    assert doc["channels"] == ["e_y0", "e_y2"] and doc["vehicle"] == "uav1"


def test_alarm_is_logged_before_it_is_sent(bus: ZenohBus) -> None:
    log = bus._alarm_log
    assert log is not None
    sent = bus.publish_alarm("uav1", FAULT)  # nobody subscribes: the put is lost, not the alarm
    assert list(log.replay()) == [sent]
    with pytest.raises(ValueError, match="event must be"):
        bus.publish_alarm("uav1", {**FAULT, "event": "maybe"})
    with pytest.raises(ConfigError, match="vehicle name"):
        bus.publish_alarm("service", FAULT)


def test_streams_are_decimated_and_non_finite_becomes_null(bus: ZenohBus,
                                                           peer: zenoh.Session) -> None:
    inbox = Inbox()
    with peer.declare_subscriber("ftc/uav1/*", inbox):
        assert bus.wait_for_subscriber("uav1", "residual", TIMEOUT_S)
        published = [bus.publish_u_add("uav1", 0.004 * k, [0.1 * k, float("nan")])
                     for k in range(4)]
        assert published == [True, False, True, False]  # decimation = 2
        assert bus.publish_residual("uav1", 0.016, [0.01, -0.02, 0.03], statistic=4.5)
        samples = inbox.wait(3)
    docs = {(d["schema"], d["t_s"]): d for _, _, d in samples}
    assert docs[("ftc.u_add/1", 0.008)]["values"] == [0.2, None]
    assert docs[("ftc.u_add/1", 0.0)]["units"] == {"t_s": "s", "values": ["1", "1"]}
    residual = docs[("ftc.residual/1", 0.016)]
    assert residual["statistic"] == 4.5 and residual["channels"] == ["e_y0", "e_y1", "e_y2"]


def test_a_batch_of_samples_is_published_per_vehicle_at_the_decimation(
        bus: ZenohBus, peer: zenoh.Session) -> None:
    """publish_streams (the batched hot path): rows of two vehicles, each vehicle decimated on
    its own count, the same documents as publish_u_add and publish_residual."""
    inbox = Inbox()
    with peer.declare_subscriber("ftc/*/u_add", inbox):
        assert bus.wait_for_subscriber("uav1", "u_add", TIMEOUT_S)
        vehicles = ("uav1", "uav1", "uav1", "uav3")
        t = np.array([0.004, 0.008, 0.012, 0.004])
        u = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, float("nan")], [0.7, 0.8]])
        e = np.zeros((4, 3))
        assert bus.publish_streams(vehicles, t, u, e, np.ones(4)) == 3   # 0.004, 0.012; uav3
        samples = inbox.wait(3)
    got = sorted((key, d["t_s"], d["values"]) for key, _, d in samples)
    assert got == [("ftc/uav1/u_add", 0.004, [0.1, 0.2]), ("ftc/uav1/u_add", 0.012, [0.5, None]),
                   ("ftc/uav3/u_add", 0.004, [0.7, 0.8])]
    assert bus._last_t_s("uav1") == 0.012


def test_gains_queryable_answers_concrete_and_wildcard(bus: ZenohBus,
                                                       peer: zenoh.Session) -> None:
    [(key, doc)] = replies(peer, "ftc/uav1/gains")
    assert key == "ftc/uav1/gains"
    assert doc["schema"] == "ftc.gains/1" and doc["vehicle"] == "uav1"
    assert doc["Kx"] == GAINS["Kx"] and doc["units"] == {"t_s": "s"}
    assert replies(peer, "ftc/uav7/gains")[0][1]["vehicle"] == "uav7"  # not yet published
    bus.publish_u_add("uav2", 1.0, [0.0, 0.0])
    assert sorted(k for k, _ in replies(peer, "ftc/*/gains")) == ["ftc/uav1/gains",
                                                                 "ftc/uav2/gains"]
    assert replies(peer, "ftc/ugv1/gains") == []  # the provider has none


def test_history_queryable_returns_alarms_after_since_seq(bus: ZenohBus,
                                                          peer: zenoh.Session) -> None:
    for event in ("raise", "clear", "raise"):
        bus.publish_alarm("uav1", {**FAULT, "event": event})
    [(key, doc)] = replies(peer, "ftc/uav1/alarm/history?since_seq=1")
    assert key == "ftc/uav1/alarm/history" and doc["schema"] == "ftc.alarm_history/1"
    assert [(a["seq"], a["event"]) for a in doc["alarms"]] == [(2, "clear"), (3, "raise")]
    assert len(replies(peer, "ftc/uav1/alarm/history")[0][1]["alarms"]) == 3
    [(kind, message)] = replies(peer, "ftc/uav1/alarm/history?since_seq=abc")
    assert kind == "error" and "since_seq" in message


def test_without_a_log_history_comes_from_memory_and_numpy_gains_become_lists() -> None:
    np = pytest.importorskip("numpy")
    with ZenohBus.open(ZenohConfig(listen=()),
                       gains_provider=lambda v: {"L": np.eye(2), "gamma": np.float64(10)}) as bus:
        bus.publish_alarm("uav1", FAULT)
        bus.publish_alarm("uav1", {**FAULT, "event": "clear"})
        # The bus's own session reaches its queryables: no second session needed.
        [(_, doc)] = replies(bus.session, "ftc/uav1/alarm/history?since_seq=1")
        assert [a["event"] for a in doc["alarms"]] == ["clear"]
        [(_, gains)] = replies(bus.session, "ftc/uav1/gains")
        assert gains["L"] == [[1.0, 0.0], [0.0, 1.0]] and gains["gamma"] == 10.0


def test_liveliness_token_is_visible_to_another_session(bus: ZenohBus,
                                                         peer: zenoh.Session) -> None:
    keys = [str(r.ok.key_expr) for r in peer.liveliness().get("ftc/service/*", timeout=TIMEOUT_S)
            if r.ok is not None]
    assert keys == ["ftc/service/gcs"]


def test_status_carries_zenoh_block(bus: ZenohBus, peer: zenoh.Session) -> None:
    inbox = Inbox()
    with peer.declare_subscriber("ftc/uav1/status", inbox):
        assert bus.wait_for_subscriber("uav1", "status", TIMEOUT_S)
        bus.publish_status("uav1", {"t_s": 3.0, "link": "ok", "drops": {"stale": 2},
                                    "units": {"age_s": "s"}, "age_s": 0.01})
        [(_, _, doc)] = inbox.wait(1)
    assert doc["schema"] == "ftc.status/1" and doc["link"] == "ok"
    assert doc["zenoh"] == {"mode": "peer", "router_connected": False, "routers": 0, "peers": 1,
                            "service": "gcs"}
    assert doc["units"] == {"t_s": "s", "zenoh": "1", "age_s": "s"}
    assert bus.router_connected() is False
    with pytest.raises(ValueError, match="t_s"):
        bus.publish_status("uav1", {"link": "ok"})


def test_seq_continues_across_restarts_with_the_log(tmp_path: Path) -> None:
    cfg = ZenohConfig(listen=())
    with AlarmLog(tmp_path / "a.jsonl") as log, ZenohBus.open(cfg, alarm_log=log) as bus:
        assert [bus.publish_alarm("uav1", FAULT)["seq"] for _ in range(2)] == [1, 2]
    with AlarmLog(tmp_path / "a.jsonl") as log, ZenohBus.open(cfg, alarm_log=log) as bus:
        assert bus.publish_alarm("uav1", FAULT)["seq"] == 3


def test_after_a_restart_the_wildcard_history_answers_for_every_logged_vehicle(
        tmp_path: Path) -> None:
    cfg = ZenohConfig(listen=())
    with AlarmLog(tmp_path / "a.jsonl") as log, ZenohBus.open(cfg, alarm_log=log) as bus:
        raised = bus.publish_alarm("uav1", FAULT)
        bus.publish_alarm("uav2", {**FAULT, "kind": "link"})
        bus.publish_alarm("uav2", {**FAULT, "kind": "link", "event": "clear"})
    with AlarmLog(tmp_path / "a.jsonl") as log, ZenohBus.open(cfg, alarm_log=log) as bus:
        found = replies(bus.session, "ftc/*/alarm/history")     # nothing published yet
        assert sorted((k, len(d["alarms"])) for k, d in found) == [("ftc/uav1/alarm/history", 1),
                                                            ("ftc/uav2/alarm/history", 2)]
        assert bus.open_alarms() == [raised]                    # what a restart must close


# -- operator control, translated ------------------------------------------------------------------

def test_control_queries_are_translated_answered_logged_and_published(tmp_path: Path) -> None:
    requests: list[ControlRequest] = []
    holder: list[ZenohBus] = []

    def handler(req: ControlRequest) -> None:            # stands in for the service
        requests.append(req)
        ok = req.action != "gamma" or req.gamma == (1.0,)
        holder[0].answer_control(req, {"accepted": ok, "reason": None if ok else "not certified",
                                       "ftc_enabled": req.enabled, "gamma": [10.0, 10.0],
                                       "t_s": 3.5})

    inbox = Inbox()
    with AlarmLog(tmp_path / "alarms.jsonl") as log, \
            ZenohBus.open(ZenohConfig(adminspace=True), alarm_log=log,
                          control_handler=handler) as bus:
        holder.append(bus)
        with zenoh.open(ZenohConfig(listen=(), connect=tuple(bus.local_endpoints()))
                        .to_zenoh_config()) as peer, \
                peer.declare_subscriber("ftc/*/operator", inbox):
            assert bus.wait_for_subscriber("uav1", "operator", TIMEOUT_S)
            [(key, off)] = replies(peer, "ftc/uav1/control/ftc?enabled=off")
            [(err, refused)] = replies(peer, "ftc/uav1/control/gamma?value=5,5")
            [(bad, unread)] = replies(peer, "ftc/uav1/control/ftc?enabled=maybe")
            [(wild, message)] = replies(peer, "ftc/*/control/ack")
            published = [d for _, _, d in inbox.wait(3)]
        logged = [d for d in log.replay() if d["schema"] == "ftc.operator/1"]
    assert key == "ftc/uav1/control/ftc" and off["schema"] == "ftc.operator/1"
    assert (off["action"], off["accepted"], off["ftc_enabled"], off["parameters"], off["t_s"]) \
        == ("ftc", True, False, {"enabled": "off"}, 3.5)
    assert err == "error" and json.loads(refused)["reason"] == "not certified"
    assert bad == "error" and "enabled must be true or false" in json.loads(unread)["reason"]
    assert wild == "error" and "one vehicle" in message
    assert [(r.action, r.enabled, r.gamma) for r in requests] == [("ftc", False, None),
                                                                  ("gamma", None, (5.0, 5.0))]
    assert [d["accepted"] for d in published] == [True, False, False]
    assert logged == published


def test_no_control_queryable_without_a_handler(bus: ZenohBus, peer: zenoh.Session) -> None:
    assert replies(peer, "ftc/uav1/control/ftc?enabled=false") == []


def test_port_zero_needs_the_admin_space_to_be_reported() -> None:
    with ZenohBus.open(ZenohConfig()) as bus:
        with pytest.raises(ConfigError, match="'zenoh.adminspace'"):
            bus.local_endpoints()
    with ZenohBus.open(ZenohConfig(adminspace=True)) as bus:
        [endpoint] = bus.local_endpoints()
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")


# -- router, client, user/password and ACL -------------------------------------------------------

ACL = """{
  enabled: true,
  default_permission: "deny",
  rules: [
    { id: "service", permission: "allow", flows: ["ingress", "egress"], key_exprs: ["ftc/**"],
      messages: ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"] },
    { id: "read", permission: "allow", flows: ["ingress", "egress"], key_exprs: ["ftc/**"],
      messages: ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"] },
    { id: "ask", permission: "allow", flows: ["ingress"],
      key_exprs: ["ftc/*/gains", "ftc/*/alarm/history"], messages: ["query"] },
    { id: "control", permission: "allow", flows: ["ingress"], key_exprs: ["ftc/*/control/*"],
      messages: ["query"] },
    { id: "deliver", permission: "allow", flows: ["egress"], key_exprs: ["ftc/**"],
      messages: ["put", "reply", "liveliness_token", "declare_queryable"] },
  ],
  subjects: [ { id: "gcs", usernames: ["gcs"] }, { id: "operator", usernames: ["operator"] },
              { id: "viewer", usernames: ["viewer"] } ],
  policies: [ { rules: ["service"], subjects: ["gcs"] },
              { rules: ["read", "ask", "control", "deliver"], subjects: ["operator"] },
              { rules: ["read", "ask", "deliver"], subjects: ["viewer"] } ],
}"""


class Router:
    """A zenoh-python session in router mode with a password dictionary and the ACL above."""

    def __init__(self, tmp: Path, listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)) -> None:
        (tmp / "users").write_text("gcs:gcs-pw\noperator:operator-pw\nviewer:viewer-pw\n")
        (tmp / "acl.json5").write_text(ACL)
        self.tmp = tmp
        cfg = ZenohConfig(mode="router", listen=listen, adminspace=True,
                          auth_dictionary_file=str(tmp / "users"), acl_file=str(tmp / "acl.json5"))
        self.session = zenoh.open(cfg.to_zenoh_config())
        self.endpoints = tuple(session_locators(self.session, "router"))

    def client(self, user: str, password: str, **kw: Any) -> ZenohConfig:
        pw = self.tmp / f"{user}-{password}.pw"
        pw.write_text(password)
        pw.chmod(0o600)
        return ZenohConfig(mode="client", listen=(), connect=self.endpoints, user=user,
                           password_file=str(pw), **kw)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    r = Router(tmp_path_factory.mktemp("router"))
    with r.session:
        yield r


def test_client_with_the_right_password_publishes_through_the_router(router: Router) -> None:
    inbox = Inbox()
    with ZenohBus.open(router.client("gcs", "gcs-pw"), gains_provider=gains_provider) as bus, \
            zenoh.open(router.client("viewer", "viewer-pw").to_zenoh_config()) as viewer, \
            viewer.declare_subscriber("ftc/*/alarm", inbox):
        assert bus.router_connected()
        assert bus.wait_for_subscriber("uav1", "alarm", TIMEOUT_S)
        sent = bus.publish_alarm("uav1", FAULT)
        [(_, encoding, doc)] = inbox.wait(1)
        assert doc == sent and encoding == "application/json"
        assert bus.publish_status("uav1", {"t_s": 1.0})["zenoh"]["router_connected"] is True


def test_wrong_or_missing_password_is_refused(router: Router) -> None:
    [endpoint] = router.endpoints
    with pytest.raises(ZenohBusError) as err:
        ZenohBus.open(router.client("gcs", "wrong-pw"))
    assert str(err.value) == (
        f"cannot open zenoh session (mode client): {endpoint} answered but refused the "
        "session; check the user and password (zenoh.user = 'gcs', zenoh.password_file)")
    anonymous = ZenohConfig(mode="client", listen=(), connect=router.endpoints)
    with pytest.raises(ZenohBusError, match="answered but refused the session; it may require"):
        ZenohBus.open(anonymous)


def test_an_unreachable_router_is_told_apart_from_a_refusal(tmp_path: Path) -> None:
    import socket

    with socket.socket() as hold:           # bound, not listening: connecting is refused
        hold.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{hold.getsockname()[1]}"
        pw = tmp_path / "pw"
        pw.write_text("gcs-pw")
        pw.chmod(0o600)
        cfg = ZenohConfig(mode="client", listen=(), connect=(endpoint,), user="gcs",
                          password_file=str(pw))
        with pytest.raises(ZenohBusError) as err:
            ZenohBus.open(cfg)
        assert str(err.value) == (f"cannot open zenoh session (mode client): unreachable: "
                                  f"{endpoint}: connection refused (nothing listens there)")
        # A peer opens all the same, and keeps trying: the bus says so.
        from gcs_service.bus.zenoh_bus import connection_warning

        with zenoh.open(ZenohConfig(listen=(), connect=(endpoint,)).to_zenoh_config()) as s:
            assert connection_warning(s, ZenohConfig(listen=(), connect=(endpoint,))) == (
                f"not connected to {endpoint}: connection refused (nothing listens there) "
                "(zenoh keeps trying)")


def test_a_listener_that_cannot_bind_names_the_endpoint_without_rust_paths() -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises(ZenohBusError) as err:
            ZenohBus.open(ZenohConfig(listen=(endpoint,)))
    message = str(err.value)
    assert message.startswith(f"cannot open zenoh session (mode peer) (listen {endpoint}): ")
    assert "Address already in use" in message and ".rs:" not in message and "\n" not in message


def test_forged_alarm_from_an_unauthorised_user_is_dropped(router: Router) -> None:
    inbox = Inbox()
    with ZenohBus.open(router.client("gcs", "gcs-pw"), gains_provider=gains_provider) as bus, \
            zenoh.open(router.client("viewer", "viewer-pw").to_zenoh_config()) as viewer, \
            zenoh.open(router.client("viewer", "viewer-pw").to_zenoh_config()) as forger, \
            viewer.declare_subscriber("ftc/*/alarm", inbox):
        assert bus.wait_for_subscriber("uav1", "alarm", TIMEOUT_S)
        forger.put("ftc/uav1/alarm", json.dumps({**FAULT, "schema": "ftc.alarm/1", "seq": 99}))
        # The router handles the forger's messages in order: once this query has been answered,
        # the put before it was either forwarded to the viewer or dropped.
        assert replies(forger, "ftc/uav1/gains")[0][0] == "ftc/uav1/gains"
        sent = bus.publish_alarm("uav1", FAULT)
        [(_, _, first)] = inbox.wait(1)
        assert first == sent


def test_the_acl_lets_the_operator_control_and_not_the_viewer(router: Router) -> None:
    """Control keys are queried by the operator and answered; the viewer's control query is
    dropped at the router (no reply, the service never sees it), its reads still answered."""
    requests: list[ControlRequest] = []
    holder: list[ZenohBus] = []

    def handler(req: ControlRequest) -> None:
        requests.append(req)
        holder[0].answer_control(req, {"accepted": True, "reason": None, "ftc_enabled": False})

    with ZenohBus.open(router.client("gcs", "gcs-pw"), gains_provider=gains_provider,
                       control_handler=handler) as bus, \
            zenoh.open(router.client("operator", "operator-pw").to_zenoh_config()) as operator, \
            zenoh.open(router.client("viewer", "viewer-pw").to_zenoh_config()) as viewer:
        holder.append(bus)
        assert replies(viewer, "ftc/uav1/control/ftc?enabled=false") == []
        assert replies(viewer, "ftc/**") == []                  # not around the rule either
        assert replies(viewer, "ftc/uav1/gains")[0][0] == "ftc/uav1/gains"
        assert requests == []
        [(key, doc)] = replies(operator, "ftc/uav1/control/ftc?enabled=false")
        assert key == "ftc/uav1/control/ftc" and doc["accepted"] is True
        assert [(r.vehicle, r.action, r.enabled) for r in requests] == [("uav1", "ftc", False)]


def test_a_command_sent_as_the_service_comes_up_is_answered(router: Router) -> None:
    """``gcs-service monitor --set-ftc`` connects and asks at once. When the service joins the
    router after the command's session did (just restarted, say), the request waits for the
    service's queryable instead of reaching nobody and reporting "no answer"."""
    holder: list[ZenohBus] = []

    def handler(req: ControlRequest) -> None:
        holder[0].answer_control(req, {"accepted": True, "reason": None, "ftc_enabled": False})

    joined = threading.Event()
    listener = router.session.info.declare_transport_events_listener(
        lambda ev: joined.set() if ev.kind == zenoh.SampleKind.PUT else None)
    out, rc = io.StringIO(), []
    command = threading.Thread(target=lambda: rc.append(send_command(
        router.client("operator", "operator-pw"), Command("uav1", "ftc", {"enabled": "false"}),
        timeout_s=TIMEOUT_S * 2, out=out)))
    command.start()
    try:
        assert joined.wait(TIMEOUT_S), "the command's session never reached the router"
        with ZenohBus.open(router.client("gcs", "gcs-pw"), control_handler=handler) as bus:
            holder.append(bus)
            command.join(TIMEOUT_S * 3)
    finally:
        command.join(TIMEOUT_S * 3)
        listener.undeclare()
    assert rc == [0]
    assert json.loads(out.getvalue())["accepted"] is True


def test_router_loss_is_seen_and_alarms_stay_in_the_log(tmp_path: Path) -> None:
    router = Router(tmp_path)
    lost = threading.Event()
    with AlarmLog(tmp_path / "alarms.jsonl") as log, \
            ZenohBus.open(router.client("gcs", "gcs-pw"), alarm_log=log) as bus:
        listener = bus.session.info.declare_transport_events_listener(
            lambda ev: lost.set() if ev.kind == zenoh.SampleKind.DELETE else None)
        assert bus.router_connected()
        router.session.close()
        assert lost.wait(TIMEOUT_S)
        assert not bus.router_connected()
        sent = bus.publish_alarm("uav1", FAULT)  # put() raises nothing; the log keeps it
        assert list(log.replay()) == [sent]
        listener.undeclare()


def test_a_client_waits_for_the_history_queryable_before_it_asks(router: Router,
                                                                 tmp_path: Path) -> None:
    """Until the service's queryable is declared, a client knows of none and a history query
    gets no reply; once it is, the wait returns at once and every instance's reply comes."""
    with zenoh.open(router.client("viewer", "viewer-pw").to_zenoh_config()) as viewer:
        assert not wait_for_queryable(viewer, "ftc/uav1/alarm/history", 0.3)
        assert query_alarm_history(viewer, "ftc/*/alarm/history", 0.3) == []
        with AlarmLog(tmp_path / "alarms.jsonl") as log, \
                ZenohBus.open(router.client("gcs", "gcs-pw"), alarm_log=log) as bus:
            sent = bus.publish_alarm("uav1", FAULT)
            assert wait_for_queryable(viewer, "ftc/uav1/alarm/history", TIMEOUT_S)
            assert query_alarm_history(viewer, "ftc/uav1/alarm/history?since_seq=0",
                                       TIMEOUT_S) == [[sent]]
            assert query_alarm_history(viewer, f"ftc/uav1/alarm/history?since_seq={sent['seq']}",
                                       TIMEOUT_S) == [[]]


def test_router_comes_back_and_the_missed_alarm_can_be_queried(tmp_path: Path) -> None:
    """The service's session outlives its router: it reconnects by itself when the router
    returns (on the port it had), and an alarm raised during the outage is in the history."""
    router = Router(tmp_path)
    events: list[zenoh.SampleKind] = []
    changed = threading.Condition()

    def on_transport(ev: Any) -> None:
        with changed:
            events.append(ev.kind)
            changed.notify_all()

    def wait_kind(kind: zenoh.SampleKind, count: int) -> bool:
        with changed:
            return changed.wait_for(lambda: events.count(kind) >= count, TIMEOUT_S * 4)

    with AlarmLog(tmp_path / "alarms.jsonl") as log, \
            ZenohBus.open(router.client("gcs", "gcs-pw"), alarm_log=log) as bus:
        listener = bus.session.info.declare_transport_events_listener(on_transport)
        before = bus.publish_alarm("uav1", {**FAULT, "event": "raise"})
        router.session.close()
        assert wait_kind(zenoh.SampleKind.DELETE, 1)
        missed = bus.publish_alarm("uav1", {**FAULT, "event": "clear"})
        back = Router(tmp_path, listen=router.endpoints)   # the same port, picked by the OS before
        try:
            assert wait_kind(zenoh.SampleKind.PUT, 1), "the service did not reconnect"
            assert bus.router_connected()
            with zenoh.open(back.client("viewer", "viewer-pw").to_zenoh_config()) as viewer:
                # The service's queryable reaches the new router after its transport is up.
                assert wait_for_queryable(viewer, "ftc/uav1/alarm/history", TIMEOUT_S * 4)
                [(key, doc)] = replies(viewer, f"ftc/uav1/alarm/history?since_seq={before['seq']}")
            assert key == "ftc/uav1/alarm/history"
            assert doc["alarms"] == [missed]
        finally:
            listener.undeclare()
            back.session.close()


# -- mutual TLS on loopback ------------------------------------------------------------------------

def _pki(tmp: Path) -> dict[str, str]:
    """A CA, a router certificate for IP 127.0.0.1, a client certificate, and a stranger's
    self-signed certificate, made with the openssl command line."""
    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=tmp, check=True, capture_output=True, timeout=60)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=ftc-test-ca")
    for name in ("router", "client"):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        (tmp / f"{name}.ext").write_text("subjectAltName=IP:127.0.0.1\n")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "stranger.key", "-out",
        "stranger.pem", "-days", "2", "-subj", "/CN=stranger", "-addext",
        "subjectAltName=IP:127.0.0.1")
    return {n: str(tmp / n) for n in ("ca.pem", "router.pem", "router.key", "client.pem",
                                       "client.key", "stranger.pem", "stranger.key")}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mutual_tls_admits_a_certified_client_and_refuses_a_stranger(tmp_path: Path) -> None:
    pki = _pki(tmp_path)
    router_cfg = ZenohConfig(mode="router", listen=("tls/127.0.0.1:0",), adminspace=True,
                             tls_root_ca=pki["ca.pem"], tls_cert=pki["router.pem"],
                             tls_key=pki["router.key"], mtls=True)
    with zenoh.open(router_cfg.to_zenoh_config()) as router:
        endpoints = tuple(session_locators(router, "router"))
        assert endpoints and all(e.startswith("tls/127.0.0.1:") for e in endpoints)

        def client(cert: str, key: str) -> ZenohConfig:
            return ZenohConfig(mode="client", listen=(), connect=endpoints,
                               tls_root_ca=pki["ca.pem"], tls_cert=cert, tls_key=key, mtls=True)

        inbox = Inbox()
        with ZenohBus.open(client(pki["client.pem"], pki["client.key"])) as bus, \
                zenoh.open(client(pki["client.pem"], pki["client.key"]).to_zenoh_config()) as viewer, \
                viewer.declare_subscriber("ftc/*/alarm", inbox):
            assert bus.router_connected()
            assert bus.wait_for_subscriber("uav1", "alarm", TIMEOUT_S)
            sent = bus.publish_alarm("uav1", FAULT)
            [(_, _, doc)] = inbox.wait(1)
            assert doc == sent
        # A certificate the router's CA did not sign: the TLS handshake fails, no session.
        with pytest.raises(ZenohBusError, match="cannot open zenoh session"):
            ZenohBus.open(client(pki["stranger.pem"], pki["stranger.key"]))


# -- a run's alarm subscription made complete from the history ----------------------------------

def test_a_run_subscription_fetches_what_it_missed_once_each_in_order(bus: ZenohBus,
                                                                       tmp_path: Path) -> None:
    """The campaign's subscriber (gcs_service.runs.live): an alarm published before its
    declaration reached the service is fetched from the history queryable; one received live
    is not received twice; the alarms end in seq order, and the JSONL holds each once."""
    from gcs_service.runs.live import _AlarmSubscription

    before = bus.publish_alarm("uav1", FAULT)          # nobody subscribed yet: only logged
    sink: list[dict[str, Any]] = []
    sub = _AlarmSubscription(bus.local_endpoints(), sink, tmp_path / "received.jsonl")
    try:
        assert bus.wait_for_subscriber("uav1", "alarm", TIMEOUT_S)
        live = bus.publish_alarm("uav1", {**FAULT, "event": "clear", "t_s": 13.0})
        log = bus._alarm_log
        assert log is not None
        fetched = sub.complete(list(log.replay()))
        assert fetched in (1, 2)                       # 2 only if the live one was late
        assert sink == [before, live]
        assert sub.complete(list(log.replay())) == 0   # nothing is missing any more
    finally:
        sub.close()
    lines = (tmp_path / "received.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["seq"] for x in lines) == [1, 2]
