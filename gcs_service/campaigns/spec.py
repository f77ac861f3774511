"""Campaign files (TOML): scenarios, grids and seeded random draws, validated before anything runs.

See ``docs/campaigns.md`` for the format. Invariants:

* Every scenario is fully expanded and validated at load time (fault kinds, actuators, onsets
  before the end, one fault per profile slot); a bad file raises one ConfigError line naming
  the file and the key, and nothing starts.
* Expansion is deterministic: the same file gives the same scenarios, names and seeds.
* The ``config`` and ``gains`` paths are relative to the campaign file
  (:func:`ftc_common.paths.resolve_in_file`); left out, they are the configuration set's.
* A campaign without ``link`` or ``predictor`` keys has the run ids (``scenario/variant``)
  and the fingerprint it had before those keys existed, so that its results still resume.
  With a link dimension a run id is ``scenario/link/variant``; a run with the predictor
  off has the variant ``gamma_<G>_no_predictor``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ftc_common.config import (FAULT_KINDS, FaultSpec, Scenario, VehicleConfig, TableReader,
                               load_vehicle_config, parse_fault, read_toml)
from ftc_common.errors import ConfigError
from ftc_common.paths import config_dir, default_config, default_synth_gains, resolve_in_file

from gcs_service.runs.injection import injections_for


@dataclass(frozen=True)
class LinkSetting:
    """One point of a campaign's link dimension (``link = [{name = ..., ...}]``).

    ``corr_delay_n`` holds every correction that many samples on the vehicle
    (SIM_CORR_DELAY_N): a round trip of that many intervals, deterministic in lockstep.
    ``netem`` puts the seeded loss/delay/jitter shim on both processes' send paths
    (:attr:`gcs_service.runs.live.LiveSpec.netem`), which runs against the clock.
    ``wdog_ms`` sets the vehicle's correction watchdog (SIM_WDOG_MS; None keeps its default
    of 5 intervals, which refuses as stale every correction delayed by 5 or more)."""

    name: str
    corr_delay_n: int = 0
    netem: str | None = None
    wdog_ms: float | None = None

    @property
    def ideal(self) -> bool:
        """No delay, no shim, the vehicle's own watchdog: the batch engine can stand in for
        the live run."""
        return self.corr_delay_n == 0 and self.netem is None and self.wdog_ms is None

    @property
    def realtime(self) -> bool:
        return self.netem is not None

    @property
    def params(self) -> tuple[tuple[str, float], ...]:
        """The vehicle parameters the run sets: SIM_CORR_DELAY_N when delayed, SIM_WDOG_MS
        when given."""
        out: tuple[tuple[str, float], ...] = ()
        if self.corr_delay_n:
            out += (("SIM_CORR_DELAY_N", float(self.corr_delay_n)),)
        if self.wdog_ms is not None:
            out += (("SIM_WDOG_MS", float(self.wdog_ms)),)
        return out

    def as_mapping(self) -> dict[str, Any]:
        return {"name": self.name, "corr_delay_n": self.corr_delay_n, "netem": self.netem,
                "wdog_ms": self.wdog_ms, "realtime": self.realtime}


@dataclass(frozen=True)
class CampaignScenario:
    name: str
    scenario: Scenario
    gammas: tuple[float | None, ...]
    """Variants run for this scenario; None is "no FTC"."""
    noise_std: tuple[float, float, float]
    seed: int
    disturbance_scale: float
    links: tuple[LinkSetting, ...] = ()
    """The link dimension; empty: none (every run on the ideal link, ids without a link)."""
    predictors: tuple[bool, ...] = (True,)
    """Predictor settings of the FTC runs (False: the service's ``--no-predictor``)."""


@dataclass(frozen=True)
class Run:
    """One run of a campaign: a scenario, its Γ (None: no FTC), link and predictor."""

    scenario: CampaignScenario
    gamma: float | None
    link: LinkSetting | None = None
    """None: the campaign has no link dimension."""
    predictor: bool = True

    @property
    def id(self) -> str:
        return run_id(self.scenario, self.gamma, self.link, self.predictor)

    @property
    def variant(self) -> str:
        return variant_name(self.gamma, self.predictor)

    @property
    def has_link(self) -> bool:
        """On a link other than the ideal one: it always runs live (no batch link model)."""
        return self.link is not None and not self.link.ideal


@dataclass(frozen=True)
class Campaign:
    name: str
    source: str
    config_path: str
    gains_path: str
    config: VehicleConfig
    scenarios: tuple[CampaignScenario, ...]
    tolerance: float
    """Recovery band on the tracking error |e|_inf."""
    detection_grace_s: float
    """A raise up to this long after a fault ends still counts as its detection."""
    settle_s: float
    """After a fault ends, raises within this long are not counted as false alarms."""
    warmup_s: float

    def runs(self) -> list[Run]:
        """Every run, in order: scenario, link, Γ, predictor (the no-FTC run once per link:
        without corrections the predictor changes nothing)."""
        out = []
        for s in self.scenarios:
            for link in s.links or (None,):
                for g in s.gammas:
                    for pred in (True,) if g is None else s.predictors:
                        out.append(Run(s, g, link, pred))
        return out


def variant_name(gamma: float | None, predictor: bool = True) -> str:
    if gamma is None:
        return "none"
    return f"gamma_{gamma:g}" + ("" if predictor else "_no_predictor")


def run_id(scenario: CampaignScenario, gamma: float | None, link: LinkSetting | None = None,
           predictor: bool = True) -> str:
    """``scenario/variant``, or ``scenario/link/variant`` with a link dimension."""
    where = "" if link is None else f"{link.name}/"
    return f"{scenario.name}/{where}{variant_name(gamma, predictor)}"


_LINK_KEYS = ("name", "corr_delay_n", "netem", "wdog_ms")
_LINK_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def _links(r: TableReader, default: tuple[LinkSetting, ...]) -> tuple[LinkSetting, ...]:
    """The ``link`` array of tables of ``r`` (``default`` without one)."""
    from ftc_common.io.netem import NetemSpec

    if not r.has("link"):
        return default
    entries = r.tables("link")
    if not entries:
        raise r.fail("link", "a non-empty array of link tables, e.g. [{name = \"ideal\"}]")
    out: list[LinkSetting] = []
    for e in entries:
        extra = sorted(set(e.data) - set(_LINK_KEYS))
        if extra:
            raise e.fail(extra[0], f"no such key (a link has {', '.join(_LINK_KEYS)})")
        name = e.string("name")
        if not _LINK_NAME.fullmatch(name) or name == "none" or name.startswith("gamma_"):
            raise e.fail("name", "letters, digits, '_', '.' or '-' (part of the run id; "
                         f"not 'none' or 'gamma_*'), got '{name}'")
        if any(x.name == name for x in out):
            raise e.fail("name", f"a unique link name, '{name}' is used twice")
        n = e.integer("corr_delay_n", 0, lo=0, hi=2500)
        netem = e.string("netem") if e.has("netem") else None
        if netem is not None:
            if "seed" in netem:
                raise e.fail("netem", "loss=P,delay=MS,jitter=MS without seed= (the vehicle "
                             "uses seed 1, the service seed 2)")
            try:
                NetemSpec.parse(netem)
            except ConfigError as exc:
                raise e.fail("netem", f"a valid --netem spec ({exc})") from None
            if n:
                raise e.fail("corr_delay_n", "0 with netem (a netem link runs in real time; "
                             "SIM_CORR_DELAY_N is the lockstep delay)")
        wdog = e.number("wdog_ms", lo=1.0, hi=10000.0) if e.has("wdog_ms") else None
        out.append(LinkSetting(name=name, corr_delay_n=n, netem=netem, wdog_ms=wdog))
    return tuple(out)


def _predictors(r: TableReader, default: tuple[bool, ...]) -> tuple[bool, ...]:
    """``predictor``: true, false, or a list of them (each one a variant of the FTC runs)."""
    if not r.has("predictor"):
        return default
    v = r.data["predictor"]
    vals = v if isinstance(v, list) else [v]
    if not vals or not all(isinstance(x, bool) for x in vals) or len(set(vals)) != len(vals):
        raise r.fail("predictor", "true, false or a list of distinct ones, e.g. [true, false]")
    return tuple(vals)


def _gammas(r: TableReader, default: tuple[float | None, ...]) -> tuple[float | None, ...]:
    if not r.has("gamma") and not r.has("compare_no_ftc"):
        return default
    g = r.vector("gamma", None, default=[10.0], lo=1.0)
    out: tuple[float | None, ...] = tuple(float(v) for v in g)
    if r.boolean("compare_no_ftc", True):
        out = (None,) + out
    return out


def _uniform(r: TableReader, name: str, rng: np.random.Generator, default: tuple[float, float]
             ) -> float:
    lo, hi = r.vector(name, 2, default=list(default)) if r.has(name) else default
    if hi < lo:
        raise r.fail(name, f"[low, high] with low <= high, got [{lo}, {hi}]")
    return float(rng.uniform(lo, hi))


def _random_scenarios(r: TableReader, base: Scenario, m: int, defaults: dict[str, Any]
                      ) -> list[dict[str, Any]]:
    count = r.integer("count", lo=1, hi=100000)
    rng = np.random.default_rng(r.integer("seed", 0, lo=0))
    kinds = r.data.get("kinds", ["bias", "sinusoid", "ramp", "intermittent", "parameter"])
    if not isinstance(kinds, list) or not kinds or any(k not in FAULT_KINDS for k in kinds):
        raise r.fail("kinds", f"a non-empty list of {', '.join(FAULT_KINDS)}")
    gam = r.vector("gamma_choices", None, default=[10.0], lo=1.0)
    n_lo, n_hi = (int(v) for v in r.vector("faults_per_scenario", 2, default=[1, 1]))
    out = []
    for i in range(count):
        n_faults = int(rng.integers(n_lo, n_hi + 1))
        faults: list[dict[str, Any]] = []
        used: set[int] = set()
        for j in range(n_faults):
            kind = str(kinds[int(rng.integers(len(kinds)))])
            slot = 2 if kind == "parameter" else int(rng.integers(m))
            if slot in used:
                continue
            used.add(slot)
            mag = _uniform(r, "magnitude", rng, (0.1, 1.0))
            sign = 1.0 if kind == "parameter" else float(rng.choice([-1.0, 1.0]))
            t0 = _uniform(r, "onset_s", rng, (3.0, base.duration_s / 2))
            t1 = min(base.duration_s, t0 + _uniform(r, "length_s", rng, (2.0, 8.0)))
            f: dict[str, Any] = {"name": f"f{j + 1}", "kind": kind, "t0_s": round(t0, 3),
                                 "t1_s": round(t1, 3)}
            if kind == "parameter":
                f["offset"] = round(0.5 * mag, 4)   # dA = A f3: keep f3 within (0, 0.5]
            else:
                f.update(actuator=slot, offset=round(sign * mag, 4))
                if kind == "sinusoid":
                    f.update(amplitude=round(0.2 * mag, 4), omega_rad_s=2.0)
                elif kind == "ramp":
                    f.update(ramp_s=2.0)
                elif kind == "intermittent":
                    f.update(period_s=2.0, duty=0.5)
            faults.append(f)
        noise = _uniform(r, "noise_std", rng, (0.0, 0.0))
        out.append({"name": f"mc{i:04d}", "faults": faults, "noise_std": [noise] * 3,
                    "seed": int(rng.integers(1, 2**24)),   # SIM_SEED is a float32: exact below 2^24
                    "gamma": [float(gam[int(rng.integers(len(gam)))])],
                    "compare_no_ftc": defaults["compare_no_ftc"]})
    return out


def _grid_scenarios(r: TableReader) -> list[dict[str, Any]]:
    keys = [k for k, v in r.data.items() if isinstance(v, list) and k not in _VARIANT_KEYS]
    fixed = {k: v for k, v in r.data.items() if k not in keys and k != "name"}
    pattern = r.string("name", "grid_" + "_".join("{%s}" % k for k in keys))
    out = []
    for combo in itertools.product(*(r.data[k] for k in keys)):
        values = dict(zip(keys, combo))
        fault = {**fixed, **values}
        try:
            name = pattern.format(**values)
        except (KeyError, IndexError, ValueError):
            raise r.fail("name", "a pattern using only the grid's list keys, e.g. "
                         "'sweep_{actuator}_{magnitude}'") from None
        for k in _VARIANT_KEYS:
            fault.pop(k, None)
        out.append({"name": name, "faults": [fault],
                    **{k: r.data[k] for k in _VARIANT_KEYS if k in r.data}})
    return out


#: Keys of a [grid] that give each of its scenarios' variants, not a grid dimension.
_VARIANT_KEYS = ("gamma", "link", "predictor")


def locate(name: str | Path) -> Path:
    """The campaign file ``name``: a path, or the bare name of one of the configuration set's
    campaigns (``smoke`` or ``smoke.toml`` is ``campaigns/smoke.toml`` there)."""
    path = Path(name)
    if path.exists() or len(path.parts) != 1:
        return path
    in_set = config_dir() / "campaigns" / (path.name if path.suffix else f"{path.name}.toml")
    return in_set if in_set.is_file() else path


def load_campaign(path: str | Path) -> Campaign:
    data = read_toml(path)
    source = str(path)
    root = TableReader(data, source)
    c = root.table("campaign")
    # Paths in the file are relative to the file; without them, the configuration set's.
    cfg_path = (resolve_in_file(c.string("config"), source, c.key("config"))
                if c.has("config") else default_config())
    gains_path = (resolve_in_file(c.string("gains"), source, c.key("gains"))
                  if c.has("gains") else default_synth_gains())
    if not Path(gains_path).is_file():
        raise c.fail("gains", f"an existing gain file, '{gains_path}' not found")
    cfg = load_vehicle_config(cfg_path)
    duration = c.number("duration_s", cfg.scenario.duration_s, lo=0.0, lo_open=True)
    base = dataclasses.replace(cfg.scenario, duration_s=duration, faults=())
    defaults = {"gamma": _gammas(c, (None, 10.0)),
                "compare_no_ftc": c.boolean("compare_no_ftc", True)}
    links0 = _links(c, ())
    preds0 = _predictors(c, (True,))
    noise0 = c.vector("noise_std", 3, default=[0.0, 0.0, 0.0], lo=0.0)
    seed0 = c.integer("seed", 1, lo=0)
    dist0 = c.number("disturbance_scale", 1.0, lo=0.0, hi=100.0)

    raw: list[tuple[TableReader, dict[str, Any]]] = []
    for s in root.tables("scenario"):
        raw.append((s, dict(s.data)))
    if root.has("grid"):
        g = root.table("grid")
        raw += [(g, d) for d in _grid_scenarios(g)]
    if root.has("random"):
        rr = root.table("random")
        raw += [(rr, d) for d in _random_scenarios(rr, base, cfg.plant.m, defaults)]
    if not raw:
        raise root.fail("scenario", "at least one [[scenario]], a [grid] or a [random] table")

    scenarios: list[CampaignScenario] = []
    names: set[str] = set()
    for i, (where, d) in enumerate(raw):
        r = TableReader(d, source, f"{where.prefix}{d.get('name', i)}.")
        name = r.string("name", f"s{i:04d}")
        if name in names:
            raise r.fail("name", f"a unique scenario name, '{name}' is used twice")
        names.add(name)
        dur = r.number("duration_s", duration, lo=0.0, lo_open=True)
        faults_raw = d.get("faults", [])
        if not isinstance(faults_raw, list):
            raise r.fail("faults", "an array of fault tables")
        faults = tuple(parse_fault(TableReader(f, source, f"{r.prefix}faults[{j}]."), cfg.plant.m, dur)
                       for j, f in enumerate(faults_raw))
        try:
            injections_for(faults)
        except ConfigError as exc:
            raise ConfigError(f"{source}: scenario '{name}': {exc}") from None
        noise = r.vector("noise_std", 3, default=list(noise0), lo=0.0)
        scen = dataclasses.replace(base, name=name, duration_s=dur, faults=faults,
                                   sensor_noise_std=noise)
        scenarios.append(CampaignScenario(
            name=name, scenario=scen, gammas=_gammas(r, defaults["gamma"]),
            noise_std=(float(noise[0]), float(noise[1]), float(noise[2])),
            seed=r.integer("seed", seed0 + i, lo=0),
            disturbance_scale=r.number("disturbance_scale", dist0, lo=0.0, hi=100.0),
            links=_links(r, links0), predictors=_predictors(r, preds0)))
    return Campaign(
        name=c.string("name", Path(path).stem), source=source, config_path=cfg_path,
        gains_path=gains_path, config=cfg, scenarios=tuple(scenarios),
        tolerance=c.number("tolerance", 0.05, lo=0.0, lo_open=True),
        detection_grace_s=c.number("detection_grace_s", 1.0, lo=0.0),
        settle_s=c.number("settle_s", 5.0, lo=0.0),
        warmup_s=c.number("warmup_s", 2.0, lo=0.0))


def fault_free_seconds(scenario: Scenario, settle_s: float, warmup_s: float) -> float:
    """Time in which a raise counts as a false alarm: after warm-up, outside every fault
    window extended by ``settle_s``."""
    t = np.arange(0.0, scenario.duration_s, 0.01)
    free = t >= warmup_s
    for f in scenario.faults:
        free &= ~((t >= f.t0_s) & (t < min(f.t1_s, scenario.duration_s) + settle_s))
    return float(free.sum() * 0.01)


def describe(fault: FaultSpec) -> str:
    where = "A" if fault.kind == "parameter" else ("delta_c", "delta_l")[fault.actuator]
    end = "end" if math.isinf(fault.t1_s) else f"{fault.t1_s:g}"
    return f"{fault.kind} {fault.offset:+g} on {where} [{fault.t0_s:g}, {end}) s"


def as_mapping(c: CampaignScenario) -> Mapping[str, Any]:
    return {"name": c.name, "duration_s": c.scenario.duration_s,
            "faults": [describe(f) for f in c.scenario.faults],
            "noise_std": list(c.noise_std), "seed": c.seed,
            "disturbance_scale": c.disturbance_scale}


def record_base(run: Run) -> dict[str, Any]:
    """The fields every record of ``run`` starts with, live or screened: its id, scenario,
    variant, Γ, spec, predictor and (with a link dimension) its link setting."""
    doc = {"run": run.id, "scenario": run.scenario.name,
           "variant": variant_name(run.gamma, run.predictor), "gamma": run.gamma,
           "spec": dict(as_mapping(run.scenario)), "predictor": run.predictor}
    if run.link is not None:
        doc["link"] = run.link.as_mapping()
    return doc
