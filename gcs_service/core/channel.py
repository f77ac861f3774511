"""One vehicle as the service sees it: its core, detector and link supervision, without I/O.

Invariants
----------
* Time is passed in twice: ``sample.t_us`` is the vehicle's sample time (what the core
  integrates); ``now_s`` is the service's local clock (what staleness is judged by).
* A rejected sample changes nothing but a counter; the observer state is never corrupted.
* While the link is stale no correction is produced; when telemetry returns, the observer is
  re-initialised from the new sample. Its pitch-rate estimate then starts at 0, so fault
  alarms are held until the statistic has fallen below the clear level once (the observer has
  converged), at least ``warmup_s`` and at most ``warmup_max_s`` after the start.
* Non-finite values never leave this module: a correction is finite and within its limits.
* A sample far from the stream's recent history (more than ``max_jump_s`` ahead of or behind
  the last accepted one, while the link is up) is held back, not stepped: the stream moves
  there only once ``jump_confirm`` such samples in a row continue one another with no
  sample of the current stream between them (a vehicle that restarted, say). One forged
  far-future time therefore cannot lock the real stream out, and a forged stream that did
  take over is left again as soon as the real one has sent ``jump_confirm`` samples.
* Operator control (:meth:`VehicleChannel.set_ftc_enabled`, :meth:`~VehicleChannel.set_gamma`,
  :meth:`~VehicleChannel.acknowledge`) is validated here and raises
  :class:`~gcs_service.core.control.ControlRefused` without changing anything when refused. With
  FTC off the channel still answers every sample, with a zero correction: the vehicle's guard
  ramps its applied u_add down at its rate limit, and its watchdog stays fed.
* An acknowledgement belongs to one raised alarm: it ends when that alarm clears or is raised
  anew.
* The link as it is (:mod:`~gcs_service.core.link_estimate`): the delay with which corrections
  are applied is estimated from the vehicle's reports. Above 0 the state predictor
  (:mod:`~gcs_service.core.predictor`) computes each correction for the moment it will be
  applied; at 0 the path is the one without it. Gamma follows the certified schedule
  (:mod:`~gcs_service.core.delay_schedule`) unless the operator chose one. A delay beyond the
  certified margin of the Gamma in force puts the channel in monitor-only and raises a link
  alarm naming the delay and the margin, at the sample that shows it; a delay near the
  vehicle's SIM_WDOG_MS, or corrections it reports stale, raise a link alarm naming both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import DetectorSettings, Plant, Rates
from ftc_common.errors import LinkError
from ftc_common.model.gains import GainSet

from gcs_service.core.control import ControlRefused, certified_gammas, check_gamma
from gcs_service.core.delay_schedule import certified_law, delay_margins
from gcs_service.core.detector import DetectorSamples, ResidualDetector
from gcs_service.core.ftc import FtcCore, gamma_matrix
from gcs_service.core.link_estimate import LinkEstimate
from gcs_service.core.predictor import (NONE_IN_FORCE, DelayPredictor, PredictorModel,
                                        predictor_model)

FloatArray = NDArray[np.float64]

OUTPUT_NAMES = ("Vh", "Vv", "theta")
Y_ABS_MAX = 1e3
"""A sample value beyond this magnitude is rejected (the channel's default)."""

WATCHDOG_NEAR = 0.8
"""A measured delay at or above this fraction of the vehicle's SIM_WDOG_MS raises the link alarm."""
WATCHDOG_HOLD_S = 1.0
"""The watchdog's link alarm clears only after this long (vehicle time) with the delay below
:data:`WATCHDOG_NEAR` and no new stale correction: a delay jittering about the bound, or
one stale correction now and then, raises it once instead of at every crossing."""


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One complete sample of one vehicle, converted at the MAVLink boundary."""

    sys_id: int
    t_us: int
    """Sample time on the vehicle's clock (µs), echoed by the correction."""
    y: FloatArray
    """[Vh (m/s), Vv (m/s), theta (rad)]."""
    u_mean: FloatArray
    """Mean commanded input over the interval ending at t_us."""
    u_add_applied: FloatArray
    """The u_add the vehicle actually applied over that interval."""
    age_ms: float = -1.0
    """Age of the correction in force over that interval at its start (ms), -1: none."""
    rejected: int = 0
    """Corrections the vehicle refused so far."""
    stale: int = 0
    """Of them, stale (older than its SIM_WDOG_MS)."""


@dataclass(frozen=True, slots=True)
class Correction:
    sys_id: int
    t_us: int
    """Sample time it answers (µs)."""
    u_add: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class AlarmEvent:
    event: str      # "raise" | "clear"
    kind: str       # "fault" | "link"
    t_s: float
    statistic: float | None
    threshold: float | None
    channels: tuple[str, ...] = ()
    reason: str | None = None
    """Why, when not the detector or the telemetry timeout: "restart" (an alarm the service's
    log left open when it stopped is closed or confirmed when it starts again),
    "delay_beyond_margin" (statistic the delay, threshold the certified margin, s) or
    "delay_near_watchdog" (statistic the delay, threshold the vehicle's SIM_WDOG_MS, s)."""
    detail: str | None = None
    """One line for the operator naming the quantities of ``reason``."""

    def as_dict(self) -> dict[str, Any]:
        doc = {"event": self.event, "kind": self.kind, "t_s": self.t_s,
               "statistic": self.statistic, "threshold": self.threshold,
               "channels": list(self.channels)}
        if self.reason is not None:
            doc["reason"] = self.reason
        if self.detail is not None:
            doc["detail"] = self.detail
        return doc


@dataclass
class ChannelCounters:
    samples: int = 0
    corrections: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {"non_finite_or_range": 0,
                                                              "out_of_order": 0,
                                                              "time_jump": 0})
    resets: int = 0
    gaps_bridged: int = 0


@dataclass(frozen=True, slots=True)
class StepOutcome:
    correction: Correction | None
    events: tuple[AlarmEvent, ...]
    t_s: float
    u_add: FloatArray
    e_y: FloatArray
    statistic: float


class VehicleChannel:
    """Observer, FTC law, detector and link state of one vehicle (N = 1).

    Parameters
    ----------
    telemetry_timeout_s : no sample for this long (local clock) raises a link alarm.
    max_gap : up to this many missing intervals are bridged (y interpolated, input held);
        a longer gap re-initialises the observer.
    warmup_s, warmup_max_s : after a (re)start fault alarms are held at least ``warmup_s``
        and then until the statistic is below the clear level, but no longer than
        ``warmup_max_s`` (sample time).
    max_jump_s : a sample further than this from the last accepted one (sample time, either
        way) is held back until confirmed; None: the telemetry timeout, or the bridged gap
        if that is longer.
    jump_confirm : consecutive, mutually continuing far samples that move the stream.
    rates : the telemetry and autopilot rates; with them the state predictor is built (its
        model needs the autopilot rate), without them the channel never predicts.
    predictor : predict corrections over the measured delay (needs ``rates``).
    gamma_schedule : choose Gamma from the certified delay schedule (``gamma`` is the largest
        allowed); False keeps ``gamma`` whatever the delay.
    """

    def __init__(self, sys_id: int, plant: Plant, gains: GainSet, detector: DetectorSettings,
                 gamma: FloatArray, dt_s: float, u_add_limit: FloatArray, *, enabled: bool = True,
                 telemetry_timeout_s: float = 0.5, max_gap: int = 25, warmup_s: float = 2.0,
                 warmup_max_s: float = 10.0, y_abs_max: float = Y_ABS_MAX,
                 max_jump_s: float | None = None, jump_confirm: int = 3,
                 rates: Rates | None = None, predictor: bool = True,
                 gamma_schedule: bool = False, core: FtcCore | None = None,
                 detector_row: ResidualDetector | None = None,
                 model: PredictorModel | None = None) -> None:
        self.sys_id = sys_id
        self.dt_s = dt_s
        self.gain_set = gains.name
        self.certified_gammas = certified_gammas(gains.certificate, plant.m)
        self.acknowledged: set[str] = set()
        """Kinds of the raised alarms an operator has acknowledged."""
        if core is None:
            core = FtcCore(plant, gains, gamma, dt_s, u_add_limit, enabled=enabled,
                           y_abs_max=y_abs_max)
        else:
            # A row of a fleet's batch core (FtcCore.row), built with the fleet's defaults.
            if not np.array_equal(core.Gamma, gamma_matrix(gamma, plant.m)):
                core.set_gamma(gamma)
            core.enabled = enabled
        self.core = core
        samples = DetectorSamples.of(detector, dt_s, plant.p)
        self.threshold = detector.threshold
        # A fleet passes a row of its batch detector (ResidualDetector.row), of these settings.
        self.detector = samples.detector() if detector_row is None else detector_row
        self._sig = samples.sigma_inv
        self.telemetry_timeout_s = telemetry_timeout_s
        self.max_gap = max_gap
        self.warmup_s = warmup_s
        self.warmup_max_s = warmup_max_s
        self._warm = True
        self.counters = ChannelCounters()
        self.link_up = False
        self.link_alarm = False
        self.fault_alarm = False
        self.last_rx_s = -np.inf
        self._started_t_s: float | None = None
        self._last_t_us: int | None = None
        self._last_y = np.zeros(plant.p)
        self._y_mid = np.zeros((1, plant.p))
        if max_jump_s is None:
            max_jump_s = max(telemetry_timeout_s, (max_gap + 1) * dt_s)
        self._jump_us = max_jump_s * 1e6           # inf (no timeout): no far samples
        self._gap_us = round(max_gap * dt_s * 1e6)
        self.jump_confirm = jump_confirm
        self._far_t_us: int | None = None     # the last held-back far sample's time
        self._far_n = 0                       # how many in a row continue one another
        # The link as it is: delay estimate, predictor, certified schedule, link alarms.
        self.link = LinkEstimate(dt_s, window=max(1, round(1.0 / dt_s)))
        if predictor and rates is not None and model is None:
            model = predictor_model(plant, gains, rates,
                                    law=certified_law(gains.certificate, "slope"))
        self.predictor = (DelayPredictor(model, dt_s, u_add_limit)
                          if predictor and model is not None else None)
        self._predicting = False
        # The margins with the predictor are those of the law it runs.
        self.margins = delay_margins(gains.certificate, self.certified_gammas, dt_s,
                                     law=model.law if model is not None else "slope")
        self.gamma_schedule = gamma_schedule
        self._gamma_max = tuple(float(g) for g in np.diag(self.core.Gamma))
        self._ftc_wanted = enabled
        self.monitor_only: str | None = None
        """Why the link holds the channel in monitor-only (the alarm's detail), or None."""
        self.watchdog_ms: float | None = None
        """The vehicle's SIM_WDOG_MS as last read from it, None until then."""
        self.watchdog_alarm: str | None = None
        self._near_t_s = -math.inf            # when the delay was last near the watchdog
        self._stale_seen = 0
        self._watched: tuple[int | None, int, float | None] = (None, 0, None)
        self.u_sent: FloatArray = self.core.u_add[0]
        """The correction of the last step (:meth:`stepped`): the core's u_add, or the
        predictor's when it predicts over the measured delay."""

    def _reset(self, sample: TelemetrySample) -> None:
        self.core.t_s = None
        self.core.reset(sample.t_us * 1e-6, sample.y)
        self.detector.reset()
        self._started_t_s = sample.t_us * 1e-6
        self._warm = True
        self.counters.resets += 1
        self.link.reset()
        if self.predictor is not None:
            self.predictor.reset()
        self._predicting = False
        self._watched = (None, self._stale_seen, self.watchdog_ms)

    def _fault_channels(self, e_y: FloatArray) -> tuple[str, ...]:
        contrib = e_y * (self._sig @ e_y)
        total = float(contrib.sum())
        if total <= 0:
            return ()
        return tuple(OUTPUT_NAMES[i] for i in np.flatnonzero(contrib > 0.2 * total))

    def _far(self, t_us: int) -> bool:
        """Hold back a far sample; True once ``jump_confirm`` of them continue one another."""
        prev = self._far_t_us
        if prev is not None and 0 < t_us - prev <= self._gap_us:
            self._far_n += 1
        else:
            self._far_n = 1
        self._far_t_us = t_us
        return self._far_n >= self.jump_confirm

    def on_sample(self, sample: TelemetrySample, now_s: float) -> StepOutcome | None:
        """Step the core with one sample; None when the sample is rejected."""
        t_s = sample.t_us * 1e-6
        moved = False
        if self.link_up and self._last_t_us is not None:
            # Order is judged within one link session: once the link has gone stale, a vehicle
            # that restarted (its time back near 0) starts a new session below.
            d_us = sample.t_us - self._last_t_us
            if d_us > self._jump_us or d_us < -self._jump_us:
                if not self._far(sample.t_us):
                    self.counters.rejected["time_jump" if d_us > 0 else "out_of_order"] += 1
                    return None
                moved = True                  # a confirmed new stream: a new session
            elif d_us <= 0:
                self.counters.rejected["out_of_order"] += 1
                return None
        try:
            gap = 0 if self._last_t_us is None else \
                int(round((sample.t_us - self._last_t_us) * 1e-6 / self.dt_s))
            if self._last_t_us is None or not self.link_up or gap > self.max_gap or moved:
                self._reset(sample)
                gap = 1                       # a new session: nothing counted as missing
            else:
                if gap > 1:
                    # Checked before anything steps: bridging steps the core on interpolated
                    # values, and a rejected sample must change nothing but a counter. (A
                    # single step checks its own sample and leaves the state untouched.)
                    self.core.check(sample.y, sample.u_mean)
                for j in range(1, gap):
                    # Bridge missing samples: y interpolated, the reported input held.
                    np.multiply(self._last_y, 1.0 - j / gap, out=self._y_mid[0])
                    self._y_mid[0] += sample.y * (j / gap)
                    self.core.step(self._last_t_us * 1e-6 + j * self.dt_s, self._y_mid,
                                   sample.u_mean)
                    self.detector.step(self.core.e_y)
                if gap > 1:
                    self.counters.gaps_bridged += 1
                self.core.step(t_s, sample.y, sample.u_mean)
        except LinkError:
            self.counters.rejected["non_finite_or_range"] += 1
            return None
        events, stat = self.stepped(sample.t_us, sample.y, now_s, gap=gap,
                                    age_ms=sample.age_ms, rejected=sample.rejected,
                                    stale=sample.stale)
        u = self.u_sent
        corr = Correction(self.sys_id, sample.t_us, tuple(u.tolist()))
        return StepOutcome(corr, tuple(events), t_s, u, self.core.e_y[0], stat)

    def plain(self, t_us: int) -> bool:
        """Whether a sample at ``t_us`` (µs) would be one ordinary step of the core: the link
        is up and the sample continues its stream (after the last one, within the jump bound,
        no interval missing). A fleet's hot path steps such samples of many vehicles in one
        batched core call and then calls :meth:`stepped`; any other sample goes through
        :meth:`on_sample`, which decides exactly as for a plain one."""
        gap = self._intervals_after_last(t_us)
        return gap is not None and gap <= min(1, self.max_gap)

    def would_bridge(self, t_us: int) -> bool:
        """Whether a sample at ``t_us`` (µs) would be stepped after bridging missing intervals:
        the link is up, it continues the stream within the jump bound, and 2 to ``max_gap``
        intervals after the last sample. The protocol may hold such a sample briefly for the
        missing one, which a jittery link delivers after it (:mod:`~gcs_service.core.reorder`)."""
        gap = self._intervals_after_last(t_us)
        return gap is not None and 2 <= gap <= self.max_gap

    def _intervals_after_last(self, t_us: int) -> int | None:
        """Telemetry intervals from the last sample to one at ``t_us`` (µs), if that sample
        continues the stream (the link up, after the last sample, within the jump bound);
        None otherwise."""
        last = self._last_t_us
        if not self.link_up or last is None:
            return None
        d_us = t_us - last
        if d_us <= 0 or d_us > self._jump_us:
            return None
        return round(d_us * 1e-6 / self.dt_s)

    def rejected_by_core(self) -> None:
        """Count a plain sample the batched core step rejected (non-finite or out of range)."""
        self.counters.rejected["non_finite_or_range"] += 1

    def stepped(self, t_us: int, y: FloatArray, now_s: float, statistic: float | None = None,
                *, gap: int = 1, age_ms: float = -1.0, rejected: int = 0, stale: int = 0
                ) -> tuple[list[AlarmEvent], float]:
        """The core has stepped with the sample at ``t_us`` (alone, or in a fleet's batch):
        link state, detector, warm-up, alarms, the link estimate (the vehicle's report on its
        corrections: ``age_ms``, ``rejected``, ``stale``; ``gap`` intervals since the last
        sample) with its schedule and alarms, and the predictor; returns the alarm events and
        the statistic. The correction to send, answering ``t_us``, is then :attr:`u_sent`.
        ``statistic``: the detector was stepped already (a fleet's batched detector step),
        with this result."""
        events: list[AlarmEvent] = []
        t_s = t_us * 1e-6
        self._last_t_us = t_us
        self._far_t_us, self._far_n = None, 0
        self._last_y[:] = y
        self.last_rx_s = now_s
        self.counters.samples += 1
        if not self.link_up:
            self.link_up = True
            if self.link_alarm:
                self.link_alarm = False
                self.acknowledged.discard("link")
                events.append(AlarmEvent("clear", "link", t_s, None, self.telemetry_timeout_s))
        stat = float(self.detector.step(self.core.e_y)[0]) if statistic is None else statistic
        e_y = self.core.e_y[0]
        if self._warm and self._started_t_s is not None:
            age = t_s - self._started_t_s
            converged = stat < self.detector.clear_level or self.threshold <= 0
            if age >= self.warmup_max_s or (age >= self.warmup_s and converged):
                self._warm = False
        # Events follow the detector's state, not its transitions of this step alone: the
        # steps that bridged a gap above may have raised or cleared it already.
        alarm = bool(self.detector.alarm[0])
        if alarm and not self.fault_alarm:
            if self._warm:
                self.detector.alarm[0] = False      # held back during warm-up
            else:
                self.fault_alarm = True
                self.acknowledged.discard("fault")
                events.append(AlarmEvent("raise", "fault", t_s, stat, self.threshold,
                                         self._fault_channels(e_y)))
        elif not alarm and self.fault_alarm:
            self.fault_alarm = False
            self.acknowledged.discard("fault")
            events.append(AlarmEvent("clear", "fault", t_s, stat, self.threshold))
        link = self.link
        link.on_sample(t_us, gap, age_ms, rejected, stale)
        watch = (link.delay_max_samples, stale, self.watchdog_ms)
        if watch != self._watched:
            # Only a change of the delay's maximum, of the stale count or of the watchdog
            # can change the schedule or an alarm: the same state costs one comparison.
            self._watched = watch
            events += self._watch_link(t_s, stale)
        u = self.core.u_add[0]
        d = self.link.delay_samples
        if d and self.predictor is not None and self.core.enabled:
            if not self._predicting:
                self.predictor.reset()
                self._predicting = True
            u = self.predictor.step(t_us, u, d, self._in_force(age_ms))
        else:
            self._predicting = False
        self.link.on_sent(True)
        self.u_sent = u
        self.counters.corrections += 1
        return events, stat

    def _in_force(self, age_ms: float) -> int | None:
        """For the predictor: the index of the sample whose correction the vehicle reports in
        force over the interval that ended at the last sample (the link estimate's
        ``in_force_us``), NONE_IN_FORCE for none, None when not reported."""
        at = self.link.in_force_us
        if at is not None:
            assert self.predictor is not None
            return round(at / self.predictor.dt_us)
        return NONE_IN_FORCE if age_ms == -1.0 else None   # -1: none in force; NaN: unknown

    def _watch_link(self, t_s: float, stale: int) -> list[AlarmEvent]:
        """Schedule Gamma for the measured delay, hold the channel in monitor-only beyond the
        certified margin, and watch the vehicle's watchdog; the alarm events of the changes."""
        events: list[AlarmEvent] = []
        dmax = self.link.delay_max_samples
        pred = self.predictor is not None
        if dmax is not None:
            if self.gamma_schedule:
                g = self.margins.schedule(self._gamma_max, dmax, pred)
                if g is not None and g != self.gamma:
                    self.core.set_gamma(np.asarray(g))
            margin = self.margins.margin(self.gamma, pred)
            if dmax > margin and self.monitor_only is None:
                delay_s, margin_s = dmax * self.dt_s, margin * self.dt_s
                self.monitor_only = (
                    f"delay {delay_s * 1e3:.0f} ms ({dmax} samples) beyond the certified margin "
                    f"{self.margins.describe(self.gamma, pred)}: monitor only")
                self._apply_enabled()
                self.acknowledged.discard("link")
                events.append(AlarmEvent("raise", "link", t_s, delay_s, margin_s,
                                         reason="delay_beyond_margin", detail=self.monitor_only))
            elif dmax <= margin and self.monitor_only is not None:
                self.monitor_only = None
                self._apply_enabled()
                self.acknowledged.discard("link")
                events.append(AlarmEvent("clear", "link", t_s, dmax * self.dt_s,
                                         margin * self.dt_s, reason="delay_beyond_margin"))
        wdog = self.watchdog_ms
        if wdog is not None:
            delay_ms = None if dmax is None else dmax * self.dt_s * 1e3
            newly_stale = stale > self._stale_seen
            near = (delay_ms is not None and delay_ms >= WATCHDOG_NEAR * wdog) or newly_stale
            if near:
                self._near_t_s = t_s
            if near and self.watchdog_alarm is None:
                shown = "unknown" if delay_ms is None else f"{delay_ms:.0f} ms"
                what = "; the vehicle reports stale corrections" if newly_stale else ""
                self.watchdog_alarm = (f"delay {shown} approaches the vehicle's SIM_WDOG_MS "
                                       f"{wdog:.0f} ms{what}")
                self.acknowledged.discard("link")
                events.append(AlarmEvent("raise", "link", t_s,
                                         None if delay_ms is None else delay_ms / 1e3,
                                         wdog / 1e3, reason="delay_near_watchdog",
                                         detail=self.watchdog_alarm))
            elif (not near and self.watchdog_alarm is not None and delay_ms is not None
                  and t_s - self._near_t_s >= WATCHDOG_HOLD_S):
                self.watchdog_alarm = None
                self.acknowledged.discard("link")
                events.append(AlarmEvent("clear", "link", t_s, delay_ms / 1e3, wdog / 1e3,
                                         reason="delay_near_watchdog"))
        self._stale_seen = stale
        return events

    @property
    def any_link_alarm(self) -> bool:
        """A link alarm is raised: the telemetry timeout's, or the delay watch's."""
        return self.link_alarm or self.monitor_only is not None or self.watchdog_alarm is not None

    def _apply_enabled(self) -> None:
        self.core.enabled = self._ftc_wanted and self.monitor_only is None

    def on_tick(self, now_s: float) -> list[AlarmEvent]:
        """Link supervision on the local clock."""
        if self.link_up and now_s - self.last_rx_s > self.telemetry_timeout_s:
            self.link_up = False
            self.link_alarm = True
            self.acknowledged.discard("link")
            t_s = (self._last_t_us or 0) * 1e-6
            events = [AlarmEvent("raise", "link", t_s, now_s - self.last_rx_s,
                                 self.telemetry_timeout_s)]
            if self.fault_alarm:
                # The detector restarts with the link; its alarm ends here, said explicitly.
                self.fault_alarm = False
                self.acknowledged.discard("fault")
                events.append(AlarmEvent("clear", "fault", t_s, None, self.threshold))
            return events
        return []

    # ------------------------------------------------------------------ operator control

    @property
    def ftc_enabled(self) -> bool:
        """The operator's choice (the link may still hold the channel in monitor-only)."""
        return self._ftc_wanted

    @property
    def gamma(self) -> tuple[float, ...]:
        """The per-input Gamma in use."""
        return tuple(float(g) for g in np.diag(self.core.Gamma))

    @property
    def last_t_s(self) -> float | None:
        """Time of the last sample accepted (s, vehicle time), None before the first."""
        return None if self._last_t_us is None else self._last_t_us * 1e-6

    def set_ftc_enabled(self, enabled: bool) -> None:
        """Turn the correction on or off; off, every following correction is zero."""
        if not isinstance(enabled, bool):
            raise ControlRefused(f"FTC on/off: expected true or false, got {enabled!r}")
        self._ftc_wanted = enabled
        self._apply_enabled()

    def set_gamma(self, gamma: tuple[float, ...] | float) -> tuple[float, ...]:
        """Use another Gamma from the next sample on; only one the gain set's certificate
        covers (:func:`~gcs_service.core.control.check_gamma`). Returns the Gamma now in use."""
        values = check_gamma(gamma, self.certified_gammas, self.core.m, self.gain_set)
        self.core.set_gamma(np.asarray(values))
        self.gamma_schedule = False          # the operator's Gamma holds whatever the delay
        self._gamma_max = values
        return values

    def acknowledge(self, kind: str | None = None) -> tuple[str, ...]:
        """Acknowledge the raised alarm of ``kind`` ("fault" | "link"), or every raised alarm
        (None); the kinds acknowledged. Refused when there is no such raised alarm."""
        raised = [k for k, on in (("fault", self.fault_alarm), ("link", self.any_link_alarm))
                  if on]
        if kind is not None and kind not in ("fault", "link"):
            raise ControlRefused(f"acknowledge: kind must be 'fault' or 'link', got {kind!r}")
        wanted = raised if kind is None else [k for k in raised if k == kind]
        if not wanted:
            what = "alarm" if kind is None else f"{kind} alarm"
            raise ControlRefused(f"acknowledge: no raised {what} on vehicle {self.sys_id}")
        self.acknowledged.update(wanted)
        return tuple(wanted)

    def confirm_link_alarm(self) -> None:
        """Start with the link alarm raised (it was raised, and not cleared, before the
        service restarted): the first sample then clears it."""
        if not self.link_up:
            self.link_alarm = True

    def status(self) -> dict[str, Any]:
        return {"sys_id": self.sys_id, "link_up": self.link_up, "link_alarm": self.any_link_alarm,
                "fault_alarm": self.fault_alarm, "samples": self.counters.samples,
                "corrections": self.counters.corrections,
                "rejected": dict(self.counters.rejected), "resets": self.counters.resets,
                "gaps_bridged": self.counters.gaps_bridged,
                "threshold": self.threshold, "calibrated": self.threshold > 0,
                "warming_up": self._warm, "ftc_enabled": self.ftc_enabled,
                "gamma": list(self.gamma), "acknowledged": sorted(self.acknowledged),
                **self.link.as_dict(), "predictor": self.predictor is not None,
                "predictor_law": (self.predictor.model.law if self.predictor is not None
                                  else None),
                "predicting": self._predicting, "gamma_schedule": self.gamma_schedule,
                "delay_margin_ms": self.margins.margin(self.gamma, self.predictor is not None)
                * self.dt_s * 1e3,
                "monitor_only": self.monitor_only, "watchdog_ms": self.watchdog_ms,
                "watchdog_alarm": self.watchdog_alarm}
