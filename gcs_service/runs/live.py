"""Run one scenario through the live loop: a vehicle process and a service process in lockstep.

This is the scenario runner shared by ``demo`` and ``campaign``. It depends on nothing but
the two console programs, UDP on 127.0.0.1 with ports the OS picks, and Zenoh, so it can be
handed to any process pool or distributed engine as ``run_live(LiveSpec) -> LiveResult``.

Steps: start ``sim-vehicle --lockstep --hold`` and ``gcs-service run`` (each prints one JSON
line with its ports), subscribe to the service's alarms on Zenoh, write the fault profiles
with PARAM_SET (echo checked) and arm them with MAV_CMD_INJECT_FAILURE (ACK checked), set
SIM_RUN = 1, wait for the vehicle to finish, stop the service, and read the vehicle's .tlog.

``LiveSpec.realtime`` runs the vehicle against the clock instead, and ``LiveSpec.netem`` puts
the seeded loss/delay shim on both send paths (``bench/bench_loss.py`` uses both).

``LiveSpec.cpus`` places a lockstep pair. In lockstep the two processes take turns, each
waiting for the other's datagram, and being woken on another CPU is what that wait costs most
(several times the work of a sample on virtual machines, ``docs/performance.md``). On two CPUs
of their own, each busy-polls for the other's answer (``--busy-poll-us``), so neither sleeps
and each keeps its caches warm; on one shared CPU, the hand-over is a wake-up on the same CPU.
They are pinned once both are up, so start-up still runs in parallel: on two CPUs their main
threads (the service's Zenoh threads stay free), on one CPU every thread of both, so that a run
placed on one CPU uses no other. Real-time runs are never pinned.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.cpus import usable_cpus
from ftc_common.config import Scenario
from ftc_common.errors import ConfigError
from ftc_common.lifetime import child_environment
from ftc_common.mavlink.tlog import frame_ids, read_tlog

from gcs_service.runs.injection import injections_for
from gcs_service.runs.mavclient import InjectionError, MavClient
from gcs_service.viz import available as viz_available

FloatArray = NDArray[np.float64]


#: Busy-polling budget of a lockstep pair on two CPUs (µs): far above a round trip (about
#: 0.1 ms), so that each waits spinning, well below anything a person would notice at the end.
BUSY_POLL_US = 2000.0

#: The MCAP recording of a run, in its directory (when recorded, :attr:`LiveSpec.record`).
RECORDING = "run.mcap"

#: Interval of the run's progress (ACTUATOR_CONTROL_TARGET on the scripted client's link), µs.
PROGRESS_INTERVAL_US = 1_000_000


@dataclass(frozen=True)
class LiveSpec:
    """Everything one live run needs; picklable."""

    config: str
    gains: str
    scenario: Scenario
    out_dir: str
    gamma: float | None = None
    """None: monitor only (no FTC)."""
    timeout_s: float = 600.0
    sensor_noise: tuple[float, float, float] | None = None
    """Sensor noise std per output (SIM_NOISE_*); None keeps the vehicle's configuration."""
    seed: int | None = None
    """Sensor-noise seed of the vehicle (its --seed)."""
    disturbance_scale: float = 1.0
    """Scale of the configured disturbance (SIM_DIST_SCALE)."""
    realtime: bool = False
    """Run the vehicle against the clock instead of in lockstep."""
    netem: str | None = None
    """Seeded loss/delay/jitter on both processes' send paths (``--netem``, without ``seed=``);
    the vehicle uses seed 1 and the service seed 2."""
    params: tuple[tuple[str, float], ...] = ()
    """Extra vehicle parameters set before the run, e.g. ``(("SIM_WDOG_MS", 150.0),)``."""
    cpus: int | str | tuple[int, ...] | None = None
    """Lockstep only, see :func:`lockstep_cpus`: None leaves both processes to the scheduler;
    one CPU pins both main threads to it; two pin the vehicle's to the first and the
    service's to the second, and both busy-poll; ``"auto"`` chooses."""
    lockstep_timeout_ms: float = 10_000.0
    """Lockstep: how long the vehicle waits for a sample's correction before stepping on
    without it, and the service's telemetry timeout. Long, so that a service or vehicle
    slowed by a loaded host delays the run instead of changing it; a run whose service died
    still ends at ``timeout_s``."""
    tlog_clock: str | None = None
    """How both tlogs are stamped (``--tlog-clock``): None is simulated time in lockstep (the
    recordings replay at the speed of the simulated flight) and the wall clock in real time;
    ``"wall"`` in lockstep records how fast the run went (``bench/bench_live.py``)."""
    record: bool | None = None
    """The service records the run as ``run.mcap`` in ``out_dir`` (``--record``); None: when
    the ``[viz]`` extra (``mcap``) is installed."""
    scheduled: bool = False
    """With ``gamma`` set: no ``--gamma``, the service's certified schedule chooses (from the
    configuration's ftc.gamma down)."""
    predictor: bool = True
    """False: the service runs with ``--no-predictor``."""
    reorder_hold_ms: float | None = None
    """The service's ``--reorder-hold-ms``; None: its default."""
    predictor_law: str | None = None
    """The service's ``--predictor-law``; None: its default."""


@dataclass
class LiveResult:
    t_s: FloatArray
    y: FloatArray
    u_add: FloatArray
    u_mean: FloatArray
    alarms: list[dict[str, Any]]
    wall_s: float
    samples: int
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def vehicle_command(config: str, gains: str, *args: str, hold: bool = True) -> list[str]:
    """``sim-vehicle`` run by this interpreter, on a port the OS picks, holding until SIM_RUN
    (unless ``hold`` is False); ``args`` are further options."""
    return [sys.executable, "-m", "sim_vehicle.cli", "--config", config, "--gains", gains,
            "--listen", "udpin://127.0.0.1:0", *(["--hold"] if hold else []), *args]


def service_command(config: str, gains: str, vehicle_ports: Iterable[int], *args: str
                    ) -> list[str]:
    """``gcs-service run`` by this interpreter, on a port the OS picks, serving the vehicles
    listening on ``vehicle_ports`` of 127.0.0.1; ``args`` are further options."""
    cmd = [sys.executable, "-m", "gcs_service.cli", "run", "--config", config, "--gains", gains,
           "--listen", "udpin://127.0.0.1:0"]
    for port in vehicle_ports:
        cmd += ["--vehicle", f"udpout://127.0.0.1:{port}"]
    return cmd + list(args)


def lockstep_cpus(choice: int | str | Sequence[int] | None) -> tuple[int, ...] | None:
    """Where a lockstep pair runs: None (left to the scheduler), one CPU for both, or two,
    the vehicle's and the service's, each then busy-polling for the other's datagram.

    ``"auto"`` takes the first two of :func:`usable_cpus`, or its only one; None where the platform cannot pin (no
    ``os.sched_setaffinity``). ``"none"`` is None; ``"N"`` or ``"A,B"`` (or ints) name CPUs,
    which must be this process's.

    Raises
    ------
    ConfigError
        For CPUs outside this process's, the same CPU twice, more than two, a platform that
        cannot pin, or any other value.
    """
    if choice is None or choice == "none":
        return None
    can_pin = hasattr(os, "sched_setaffinity") and hasattr(os, "sched_getaffinity")
    if choice == "auto":
        return usable_cpus()[:2] if can_pin else None
    try:
        if isinstance(choice, str):
            cpus = tuple(int(c) for c in choice.split(","))
        elif isinstance(choice, int):
            cpus = (choice,)
        else:
            cpus = tuple(int(c) for c in choice)
    except (TypeError, ValueError):
        raise ConfigError(f"cpus {choice!r}: expected auto, none, a CPU number or two "
                          f"(vehicle,service)") from None
    if not 1 <= len(cpus) <= 2 or len(set(cpus)) != len(cpus):
        raise ConfigError(f"cpus {choice!r}: expected one CPU, or two different ones")
    if not can_pin:
        raise ConfigError(f"cpus {choice!r}: this platform cannot pin processes to a CPU")
    allowed = sorted(os.sched_getaffinity(0))
    for cpu in cpus:
        if cpu not in allowed:
            raise ConfigError(f"cpu {cpu}: not one of the CPUs this process may use "
                              f"({', '.join(map(str, allowed))})")
    return cpus


def _threads(pid: int) -> list[int]:
    """The thread ids of ``pid`` (its main thread's alone where /proc cannot list them)."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except (OSError, ValueError):
        return [pid]


def _pin(pids: Sequence[int], cpus: Sequence[int]) -> bool:
    """Pin ``pids[i]`` to ``cpus[i]``; False (nothing raised) if one cannot be, e.g. because
    it has exited: the run then shows why on its own.

    On two CPUs only the main threads are pinned (each busy-polls its CPU; the service's Zenoh
    threads stay free to run elsewhere). On one shared CPU every thread of both programs is,
    so that a run placed on one CPU (a Ray task reserving one, a pool worker's slot) uses that
    CPU and no other; threads started later inherit it from the thread that starts them."""
    try:
        for i, pid in enumerate(pids):
            os.sched_setaffinity(pid, {cpus[i] if len(cpus) > 1 else cpus[0]})
            if len(cpus) > 1:
                continue
            for tid in _threads(pid):
                if tid == pid:
                    continue              # the main thread, pinned above
                try:
                    os.sched_setaffinity(tid, {cpus[0]})
                except ProcessLookupError:
                    pass                  # a thread that ended in the meantime
    except OSError:
        return False
    return True


async def _spawn(cmd: list[str], log_path: Path, pass_fds: tuple[int, ...] = (),
                 bound: bool = False) -> asyncio.subprocess.Process:
    """``bound``: the program dies with this process (:mod:`ftc_common.lifetime`), as the
    two programs of a run do, so that a killed campaign worker leaves none behind."""
    err = open(log_path, "wb")  # noqa: SIM115 - closed when the process ends
    try:
        return await asyncio.create_subprocess_exec(
            *cmd, stdout=asyncio.subprocess.PIPE, stderr=err, pass_fds=pass_fds,
            env=(child_environment if bound else dict)({**os.environ, "PYTHONUNBUFFERED": "1"}))
    finally:
        err.close()


async def _listening(proc: asyncio.subprocess.Process, cmd: list[str], log_path: Path,
                     timeout_s: float) -> dict[str, Any]:
    """The one JSON line a started program prints once it listens."""
    assert proc.stdout is not None
    try:
        line = await asyncio.wait_for(proc.stdout.readline(), timeout_s)
    except TimeoutError:
        proc.kill()
        raise InjectionError(f"{cmd[2]} did not report its port within {timeout_s:g} s "
                             f"(see {log_path})") from None
    if not line:
        await proc.wait()
        tail = log_path.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
        raise InjectionError(f"{cmd[2]} exited with {proc.returncode}: {tail[0]}")
    return json.loads(line)  # type: ignore[no-any-return]


async def start_process(cmd: list[str], log_path: Path, timeout_s: float
                        ) -> tuple[asyncio.subprocess.Process, dict[str, Any]]:
    """Start ``sim-vehicle`` or ``gcs-service run`` (a command from :func:`vehicle_command` or
    :func:`service_command`), its stderr to ``log_path``, and wait for its listening line.

    Returns the process and the line's JSON (``port``, and ``zenoh`` endpoints for the
    service). Raises :class:`InjectionError` naming the log if the process exits first or
    says nothing within ``timeout_s``. Stop it with :func:`stop_process`.
    """
    proc = await _spawn(cmd, log_path)
    return proc, await _listening(proc, cmd, log_path, timeout_s)


def _bound_udp_socket() -> socket.socket:
    """A UDP socket on 127.0.0.1 and a port the OS picks, for a vehicle to inherit."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 0))
    except OSError:
        sock.close()
        raise
    return sock


async def stop_process(proc: asyncio.subprocess.Process, timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout_s``; the exit status (0 if it was killed)."""
    if proc.returncode is None:
        proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), timeout_s)
        except TimeoutError:
            proc.kill()
            await proc.wait()
    return proc.returncode or 0


def read_vehicle_tlog(path: Path, sysid: int = 1) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Samples sent by the vehicle: t (s), y (T, 3), u_mean (T, 2), u_add applied (T, 2).

    A record is one frame: its MAVLink 2 header says whose and what it is, so only the
    vehicle's telemetry is decoded. A frame counts only if it is one whole MAVLink 2 frame
    with a good CRC (``mavlink_fast.scan``); its payload is unpacked with the message class's
    own layout, the trailing zeros MAVLink 2 strips put back, giving the values pymavlink
    would decode.
    """
    from pymavlink.dialects.v20 import common as mavlink2

    from ftc_common.mavlink import telemetry as tm
    from ftc_common.mavlink.fast import scan

    att_id, pos_id = mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    act_id = mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET
    wanted = (att_id, pos_id, act_id)
    (m0, m1), (a0, a1) = tm.ACT_U_MEAN, tm.ACT_U_APPLIED
    att: dict[int, float] = {}
    pos: dict[int, tuple[float, float]] = {}
    rows = []
    for _t, frame in read_tlog(path):
        ids = frame_ids(frame)
        if ids is None or ids[0] != sysid or ids[1] not in wanted:
            continue
        found = scan(frame)
        if not found or len(found) != 1:
            continue                          # not one whole frame with a good CRC: skipped
        plan, mlen = found[0][0], found[0][5]
        size = plan.size
        body = frame[10:10 + min(mlen, size)]
        t = plan.cls.unpacker.unpack(body + bytes(size - len(body)))
        msg_id = ids[1]
        if msg_id == att_id:
            att[t[0]] = t[tm.ATT_PITCH]                   # by time_boot_ms
        elif msg_id == pos_id:
            pos[t[0]] = (t[tm.POS_VX], t[tm.POS_VZ])      # by time_boot_ms
        else:
            ms = t[0] // 1000                             # time_usec
            if ms in att and ms in pos:
                rows.append((t[0] * 1e-6, pos[ms][0], pos[ms][1], att.pop(ms),
                             t[m0], t[m1], t[a0], t[a1]))
                pos.pop(ms)
    if not rows:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2))
    a = np.array(sorted(rows))
    return a[:, 0], a[:, 1:4], a[:, 4:6], a[:, 6:8]


async def run_live_async(spec: LiveSpec, progress: Callable[[float], None] | None = None
                         ) -> LiveResult:
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("vehicle.tlog", "service.tlog", "alarms.jsonl", "alarms_service.jsonl",
                  RECORDING):
        # A run directory holds one run: recordings of an earlier attempt are replaced.
        (out / stale).unlink(missing_ok=True)
    cpus = None if spec.realtime else lockstep_cpus(spec.cpus)
    poll = [] if cpus is None or len(cpus) < 2 else ["--busy-poll-us", f"{BUSY_POLL_US:g}"]
    t_start = time.monotonic()
    # The vehicle's socket is bound here, so its port is known at once and the two programs
    # start (and import) side by side; the vehicle inherits the socket (--listen-fd).
    vsock = _bound_udp_socket()
    vport = vsock.getsockname()[1]
    veh_cmd = vehicle_command(spec.config, spec.gains, "--exit-at-end",
                              "--listen-fd", str(vsock.fileno()),
                              "--tlog", str(out / "vehicle.tlog"), *poll)
    if not spec.realtime:
        veh_cmd += ["--lockstep", "--lockstep-timeout-ms", f"{spec.lockstep_timeout_ms:g}"]
    tlog_clock = spec.tlog_clock or ("wall" if spec.realtime else "sim")
    veh_cmd += ["--tlog-clock", tlog_clock]
    if spec.seed is not None:
        veh_cmd += ["--seed", str(spec.seed)]
    if spec.netem:
        veh_cmd += ["--netem", f"{spec.netem},seed=1"]
    try:
        vehicle = await _spawn(veh_cmd, out / "vehicle.log", pass_fds=(vsock.fileno(),),
                               bound=True)
    finally:
        vsock.close()                     # the vehicle holds its own copy
    service = None
    alarms: list[dict[str, Any]] = []
    fetched = 0
    try:
        svc_cmd = service_command(spec.config, spec.gains, [vport],
                                  "--zenoh-listen", "tcp/127.0.0.1:0", "--zenoh-adminspace",
                                  "--alarm-log", str(out / "alarms_service.jsonl"),
                                  "--tlog", str(out / "service.tlog"),
                                  "--tlog-clock", tlog_clock, *poll)
        if not spec.realtime:
            # In lockstep a silence on the local clock is the host's load, not the link: the
            # service's link timeout waits as long as the vehicle does for a correction, so
            # that a loaded host slows the run instead of resetting its observer.
            svc_cmd += ["--telemetry-timeout-ms", f"{spec.lockstep_timeout_ms:g}"]
        if spec.record or (spec.record is None and viz_available("mcap")):
            svc_cmd += ["--record", str(out / RECORDING)]
        if spec.gamma is None:
            svc_cmd += ["--no-ftc"]
        elif not spec.scheduled:
            svc_cmd += ["--gamma", f"{spec.gamma:g}"]
        if not spec.predictor:
            svc_cmd += ["--no-predictor"]
        if spec.predictor_law is not None:
            svc_cmd += ["--predictor-law", spec.predictor_law]
        if spec.reorder_hold_ms is not None:
            svc_cmd += ["--reorder-hold-ms", f"{spec.reorder_hold_ms:g}"]
        if spec.netem:
            svc_cmd += ["--netem", f"{spec.netem},seed=2"]
        service = await _spawn(svc_cmd, out / "service.log", bound=True)
        vinfo = await _listening(vehicle, veh_cmd, out / "vehicle.log", 30.0)
        if int(vinfo["port"]) != vport:
            raise InjectionError(f"sim_vehicle.cli listens on port {vinfo['port']}, "
                                 f"not on the inherited socket's {vport}")
        sinfo = await _listening(service, svc_cmd, out / "service.log", 60.0)
        sub = _subscribe_alarms(sinfo.get("zenoh", []), alarms, out / "alarms.jsonl")
        try:
            async with MavClient(("127.0.0.1", int(vinfo["port"]))) as cli:
                await cli.connect()
                await cli.set_param("SIM_DURATION", spec.scenario.duration_s)
                for name, value in spec.params:
                    await cli.set_param(name, float(value))
                if spec.disturbance_scale != 1.0:
                    await cli.set_param("SIM_DIST_SCALE", spec.disturbance_scale)
                if spec.sensor_noise is not None:
                    for name, v in zip(("SIM_NOISE_VH", "SIM_NOISE_VV", "SIM_NOISE_TH"),
                                       spec.sensor_noise):
                        await cli.set_param(name, v)
                from pymavlink.dialects.v20 import common as mavlink2
                for inj in injections_for(spec.scenario.faults):
                    for name, value in inj.params:
                        await cli.set_param(name, float(value))
                    await cli.command_long(mavlink2.MAV_CMD_INJECT_FAILURE, *inj.command)
                quiet = await _quiet_link(cli)
                seen = [0.0]

                def on_frame(frame: Any) -> None:
                    if frame.name == "ACTUATOR_CONTROL_TARGET":
                        seen[0] = max(seen[0], frame.msg.time_usec * 1e-6)

                cli.on_frame = on_frame
                if cpus is not None and not _pin((vehicle.pid, service.pid), cpus):
                    cpus = None
                await cli.set_param("SIM_RUN", 1.0)
                waiter = asyncio.ensure_future(vehicle.wait())
                try:
                    deadline = time.monotonic() + spec.timeout_s
                    while not waiter.done():
                        if progress is not None:
                            progress(min(seen[0], spec.scenario.duration_s))
                        if time.monotonic() > deadline:
                            raise InjectionError(
                                f"vehicle did not finish within {spec.timeout_s:g} s "
                                f"(last seen t = {seen[0]:.1f} s)")
                        await asyncio.wait([waiter], timeout=0.25)
                finally:
                    if not waiter.done():
                        waiter.cancel()
                if sub is not None:
                    from gcs_service.bus.alarm_log import alarms_only, replay_file

                    logged = alarms_only(replay_file(out / "alarms_service.jsonl"))
                    await asyncio.to_thread(sub.complete, logged)
                    fetched = sub.fetched
        finally:
            if sub is not None:
                sub.close()
    finally:
        if service is not None:
            await stop_process(service)
        await stop_process(vehicle)
    t, y, u_mean, u_applied = read_vehicle_tlog(out / "vehicle.tlog")
    # u_add applied over (t_k, t_k+1] is reported with sample k+1.
    u_add = np.vstack([u_applied[1:], u_applied[-1:]]) if len(t) else u_applied
    return LiveResult(t_s=t, y=y, u_add=u_add, u_mean=u_mean, alarms=alarms,
                      wall_s=time.monotonic() - t_start, samples=len(t),
                      extra={"client_telemetry": "1 Hz" if quiet else "every sample",
                             "cpus": None if cpus is None else list(cpus),
                             "alarms_fetched": fetched,
                             "busy_poll_us": BUSY_POLL_US if poll else 0.0})


async def _quiet_link(cli: MavClient) -> bool:
    """Ask for one ACTUATOR_CONTROL_TARGET per simulated second (its time_usec is the
    progress) and no other telemetry on the client's link: the client only watches the run
    and must not compete for the CPU with the two processes it measures; the service's link
    keeps every sample. False if the vehicle refuses (the run then goes on, the client taking
    every sample)."""
    from pymavlink.dialects.v20 import common as mavlink2

    try:
        await cli.set_message_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE, -1)
        await cli.set_message_interval(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1)
        await cli.set_message_interval(mavlink2.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
                                       PROGRESS_INTERVAL_US)
    except InjectionError:
        for msg_id in (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            try:
                await cli.set_message_interval(msg_id, 0)   # undo what was accepted
            except InjectionError:
                pass
        return False
    return True


#: How long the end of a run waits for alarms still in flight on the live subscription before
#: asking the service's history queryable for them.
ALARM_SETTLE_S = 1.0


class _AlarmSubscription:
    """A plain Zenoh subscriber on the service's alarms, appending each to a JSONL file.

    A subscriber sees only what is published after its declaration has reached the
    publisher, and a run may end while an alarm is still in flight. :meth:`complete` closes
    both gaps as any Zenoh client of the service does: the service's durable log and its
    ``ftc/<vehicle>/alarm/history`` queryable guarantee that no alarm is lost
    (:mod:`gcs_service.bus.zenoh_bus`)."""

    def __init__(self, endpoints: list[str], sink: list[dict[str, Any]], path: Path) -> None:
        import threading

        import zenoh

        from gcs_service.bus.zenoh_config import ZenohConfig

        # A loopback-only peer that connects to the given endpoints and listens nowhere.
        conf = ZenohConfig(listen=(), connect=tuple(endpoints)).to_zenoh_config()
        self._fh = open(path, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._sink = sink
        self._seen: set[tuple[Any, Any]] = set()
        self._lock = threading.Condition()
        self.fetched = 0
        """Alarms that came from the history queryable, not from the live subscription."""
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("ftc/*/alarm", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        self._add(json.loads(sample.payload.to_string()))

    def _add(self, doc: dict[str, Any]) -> bool:
        key = (doc.get("vehicle"), doc.get("seq"))
        with self._lock:
            if key in self._seen:
                return False
            self._seen.add(key)
            self._sink.append(doc)
            self._fh.write(json.dumps(doc) + "\n")
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._lock.notify_all()
        return True

    def complete(self, logged: Iterable[dict[str, Any]], settle_s: float = ALARM_SETTLE_S,
                 timeout_s: float = 5.0) -> int:
        """Make the alarms received hold every alarm of ``logged`` (the service's log, while
        the service still runs): wait up to ``settle_s`` for those in flight, then fetch the
        rest from the service's history queryable. Returns how many were fetched; the
        received alarms are then in ``(vehicle, seq)`` order."""
        want = {(d.get("vehicle"), d.get("seq")) for d in logged}
        with self._lock:
            self._lock.wait_for(lambda: want <= self._seen, timeout=settle_s)
            missing = want - self._seen
        if not missing:
            return 0
        from gcs_service.bus.zenoh_bus import query_alarm_history

        fetched = 0
        for docs in query_alarm_history(self.session, "ftc/*/alarm/history?since_seq=0",
                                        timeout_s):
            for doc in docs:
                if (doc.get("vehicle"), doc.get("seq")) in missing:
                    fetched += self._add(doc)
        with self._lock:
            self._sink.sort(key=lambda d: (str(d.get("vehicle")), int(d.get("seq") or 0)))
        self.fetched += fetched
        return fetched

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
        self._fh.close()


def _subscribe_alarms(endpoints: list[str], sink: list[dict[str, Any]], path: Path
                      ) -> _AlarmSubscription | None:
    return _AlarmSubscription(endpoints, sink, path) if endpoints else None


def run_live(spec: LiveSpec) -> LiveResult:
    """Blocking entry point (one event loop per call), suitable for a process pool."""
    return asyncio.run(run_live_async(spec))
