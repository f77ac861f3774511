"""Configuration: TOML files loaded once into a tree of frozen dataclasses.

Invariants
----------
* Every matrix has the shape the plant implies and only finite entries.
* Every error raised here is a :class:`~ftc_common.errors.ConfigError` whose message is one
  line naming the file, the key and what was expected.
* Nothing here holds global state; callers pass the loaded objects around.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

FloatArray = NDArray[np.float64]

FAULT_KINDS = ("bias", "step", "sinusoid", "ramp", "intermittent", "parameter")


class TableReader:
    """Typed access to one TOML table, with errors that name file and key."""

    def __init__(self, data: Mapping[str, Any], source: str, prefix: str = "") -> None:
        self.data = data
        self.source = source
        self.prefix = prefix

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, expected: str) -> ConfigError:
        return ConfigError(f"{self.source}: key '{self.key(name)}': expected {expected}")

    def has(self, name: str) -> bool:
        return name in self.data

    def table(self, name: str, *, required: bool = True) -> "TableReader":
        value = self.data.get(name)
        if value is None:
            if required:
                raise self.fail(name, "a table")
            value = {}
        if not isinstance(value, Mapping):
            raise self.fail(name, "a table")
        return TableReader(value, self.source, f"{self.key(name)}.")

    def tables(self, name: str) -> list["TableReader"]:
        value = self.data.get(name, [])
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(name, "an array of tables")
        return [TableReader(v, self.source, f"{self.key(name)}[{i}].") for i, v in enumerate(value)]

    def number(self, name: str, default: float | None = None, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False) -> float:
        if name not in self.data:
            if default is None:
                raise self.fail(name, "a number (missing)")
            return default
        value = self.data[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(name, f"a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(name, "a finite number")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise self.fail(name, f"a number {'>' if lo_open else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            raise self.fail(name, f"a number <= {hi}, got {value}")
        return value

    def integer(self, name: str, default: int | None = None, *, lo: int | None = None,
                hi: int | None = None) -> int:
        if name not in self.data:
            if default is None:
                raise self.fail(name, "an integer (missing)")
            return default
        value = self.data[name]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"an integer, got {type(value).__name__}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.fail(name, f"an integer in [{lo}, {hi}], got {value}")
        return value

    def string(self, name: str, default: str | None = None,
               choices: Sequence[str] | None = None) -> str:
        if name not in self.data:
            if default is None:
                raise self.fail(name, "a string (missing)")
            return default
        value = self.data[name]
        if not isinstance(value, str):
            raise self.fail(name, "a string")
        if choices is not None and value not in choices:
            raise self.fail(name, f"one of {', '.join(choices)}, got '{value}'")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.data.get(name, default)
        if not isinstance(value, bool):
            raise self.fail(name, "true or false")
        return value

    def matrix(self, name: str, shape: tuple[int | None, int | None],
               default: FloatArray | None = None) -> FloatArray:
        if name not in self.data:
            if default is None:
                raise self.fail(name, f"a {_shape_text(shape)} matrix (missing)")
            return default
        return as_matrix(self.data[name], shape, f"{self.source}: key '{self.key(name)}'")

    def vector(self, name: str, size: int | None, default: Sequence[float] | None = None,
               *, lo: float | None = None) -> FloatArray:
        if name not in self.data:
            if default is None:
                raise self.fail(name, f"a list of {size} numbers (missing)")
            return np.asarray(default, dtype=float)
        value = self.data[name]
        where = f"{self.source}: key '{self.key(name)}'"
        vec = as_vector(value, size, where)
        if lo is not None and np.any(vec < lo):
            raise ConfigError(f"{where}: expected every entry >= {lo}")
        return vec

    def weight(self, name: str, size: int) -> FloatArray:
        """A weight matrix given as a positive scalar (times I) or as a full SPD matrix."""
        value = self.data.get(name)
        where = f"{self.source}: key '{self.key(name)}'"
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value) or value <= 0:
                raise ConfigError(f"{where}: expected a positive finite scalar or matrix")
            return float(value) * np.eye(size)
        mat = as_matrix(value, (size, size), where)
        if not np.allclose(mat, mat.T) or np.linalg.eigvalsh((mat + mat.T) / 2).min() <= 0:
            raise ConfigError(f"{where}: expected a symmetric positive definite matrix")
        return mat


def _shape_text(shape: tuple[int | None, int | None]) -> str:
    return "x".join("n" if s is None else str(s) for s in shape)


def as_matrix(value: Any, shape: tuple[int | None, int | None], where: str) -> FloatArray:
    """Convert a nested list to a finite float matrix of the given shape (None = any)."""
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ConfigError(f"{where}: expected a {_shape_text(shape)} matrix as a list of rows")
    widths = {len(r) for r in value}
    if len(widths) != 1:
        raise ConfigError(f"{where}: expected rows of equal length, got lengths {sorted(widths)}")
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for r in value for x in r):
        # Checked before converting: numpy would turn "0.44" into 0.44 and True into 1.0.
        raise ConfigError(f"{where}: expected numbers only")
    mat = np.array(value, dtype=float)
    rows, cols = shape
    if (rows is not None and mat.shape[0] != rows) or (cols is not None and mat.shape[1] != cols):
        raise ConfigError(
            f"{where}: expected a {_shape_text(shape)} matrix, got {mat.shape[0]}x{mat.shape[1]}")
    if not np.all(np.isfinite(mat)):
        raise ConfigError(f"{where}: expected finite entries, found NaN or inf")
    return mat


def as_vector(value: Any, size: int | None, where: str) -> FloatArray:
    if not isinstance(value, list) or any(isinstance(x, bool) or not isinstance(x, (int, float))
                                          for x in value):
        raise ConfigError(f"{where}: expected a list of {size or 'n'} numbers")
    vec = np.array(value, dtype=float)
    if size is not None and vec.shape != (size,):
        raise ConfigError(f"{where}: expected {size} numbers, got {vec.shape[0]}")
    if not np.all(np.isfinite(vec)):
        raise ConfigError(f"{where}: expected finite entries, found NaN or inf")
    return vec


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; any I/O or syntax problem becomes one ConfigError line."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True, slots=True)
class Plant:
    """The plant (40): x' = (A + dA) x + B u + E f + D w, y = C x, with dA = A f3."""

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    E: FloatArray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True, slots=True)
class Rates:
    telemetry_rate_hz: float
    """Samples per second sent by the vehicle (Hz)."""
    autopilot_rate_hz: float
    """Rate of the discrete nominal autopilot (Hz); a multiple of the telemetry rate."""
    plant_substeps: int
    """Integration substeps per telemetry interval for a continuous autopilot."""

    @property
    def dt_s(self) -> float:
        return 1.0 / self.telemetry_rate_hz


@dataclass(frozen=True, slots=True)
class Sinusoid:
    amplitude: float
    omega_rad_s: float
    phase_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One fault: actuator (additive, f in (40)) or parameter (dA = A * value).

    kind:
      bias / step  value = offset on [t0, t1)
      sinusoid     value = offset + amplitude sin(omega t)
      ramp         value = offset * (t - t0) / ramp_s, saturated at offset
      intermittent value = offset while (t - t0) mod period_s < duty * period_s
      parameter    dA = A * offset on [t0, t1)
    """

    name: str
    kind: str
    actuator: int
    offset: float
    amplitude: float
    omega_rad_s: float
    t0_s: float
    t1_s: float
    ramp_s: float = 1.0
    period_s: float = 1.0
    duty: float = 0.5


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    duration_s: float
    x0: FloatArray
    u_ref: FloatArray
    sensor_noise_std: FloatArray
    seed: int
    disturbance: tuple[Sinusoid, ...]
    faults: tuple[FaultSpec, ...]


@dataclass(frozen=True, slots=True)
class FtcSettings:
    gammas: tuple[float, ...]
    """Scalar learning rates compared offline (Gamma = n I)."""
    gamma: FloatArray
    """Per-input Gamma of the live service."""
    u_add_limit: FloatArray
    """|u_add_i| bound, input units."""
    u_add_rate_limit_per_s: FloatArray
    """Vehicle-side slew bound, input units per second."""
    predictor_law: str = "slope"
    """The service's state predictor law over a delayed link: "slope" (the fault estimate
    extrapolated along its slope) or "held" (gcs_service.core.predictor)."""


@dataclass(frozen=True, slots=True)
class SynthesisSettings:
    Q: FloatArray
    R: FloatArray
    alpha: float
    delta: float
    gamma: float
    kx_profile: str
    region_decay_rad_s: float
    region_radius_rad_s: float
    region_damping_deg: float
    k_iterations: int
    max_gain_norm: float
    disk_center: float = 0.0
    """Discrete profile: eig(Phi + Gamma Kx) in the disk |z - disk_center| <= disk_radius."""
    disk_radius: float = 0.99
    kx_max_norm: float = 40.0
    """Discrete profile: bound on ||Kx|| (the actuator effort the design may spend)."""


@dataclass(frozen=True, slots=True)
class DetectorSettings:
    window_s: float
    target_false_alarm_per_h: float
    clear_ratio: float
    clear_hold_s: float
    raise_hold_s: float
    threshold: float
    """0 means not calibrated; the service then refuses to raise fault alarms."""
    sigma_inv: FloatArray | None = None
    """Inverse covariance of the fault-free residual (p x p); identity when not calibrated."""
    calibration_runs: int = 32
    """Seeded fault-free runs used by ``gcs-service calibrate``."""
    calibration_duration_s: float = 300.0
    calibration_noise_std: FloatArray | None = None
    """Sensor noise std per output during calibration (output units)."""
    calibration_seed: int = 1000
    calibration_margin: float = 0.25
    """The threshold is the quantile times (1 + margin)."""
    calibration_segment_s: float = 10.0


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """Everything loaded from a vehicle file such as ``config/vtol.toml``."""

    source: str
    plant: Plant
    rates: Rates
    scenario: Scenario
    ftc: FtcSettings
    synthesis: SynthesisSettings
    detector: DetectorSettings
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)


def _plant(r: TableReader) -> Plant:
    A = r.matrix("A", (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise r.fail("A", f"a square matrix, got {A.shape[0]}x{A.shape[1]}")
    B = r.matrix("B", (n, None))
    C = r.matrix("C", (None, n))
    D = r.matrix("D", (n, None))
    E = r.matrix("E", (n, B.shape[1]), default=B)
    if np.linalg.matrix_rank(C) < C.shape[0]:
        raise r.fail("C", "full row rank (C+ = C^T (C C^T)^-1 of (37) must exist)")
    return Plant(A=A, B=B, C=C, D=D, E=E)


def parse_fault(r: TableReader, m: int, duration_s: float | None) -> FaultSpec:
    kind = r.string("kind", choices=FAULT_KINDS)
    actuator = -1 if kind == "parameter" else r.integer("actuator", lo=0, hi=m - 1)
    t0 = r.number("t0_s", lo=0.0)
    if duration_s is not None and t0 >= duration_s:
        raise r.fail("t0_s", f"an onset before the end of the scenario ({duration_s} s)")
    t1 = r.number("t1_s", default=math.inf if duration_s is None else duration_s, lo=0.0)
    if t1 <= t0:
        raise r.fail("t1_s", f"a time after t0_s = {t0}")
    offset = r.number("offset", default=r.number("magnitude", 0.0))
    return FaultSpec(
        name=r.string("name", default=f"{kind}{actuator if actuator >= 0 else ''}@{t0:g}"),
        kind=kind,
        actuator=actuator,
        offset=offset,
        amplitude=r.number("amplitude", 0.0),
        omega_rad_s=r.number("omega_rad_s", 0.0),
        t0_s=t0,
        t1_s=t1,
        ramp_s=r.number("ramp_s", 1.0, lo=0.0, lo_open=True),
        period_s=r.number("period_s", 1.0, lo=0.0, lo_open=True),
        duty=r.number("duty", 0.5, lo=0.0, hi=1.0),
    )


def parse_scenario(r: TableReader, plant: Plant) -> Scenario:
    duration = r.number("duration_s", lo=0.0, lo_open=True)
    dist = tuple(Sinusoid(d.number("amplitude"), d.number("omega_rad_s"), d.number("phase_rad", 0.0))
                 for d in r.tables("disturbance"))
    if dist and plant.D.shape[1] != 1:
        raise r.fail("disturbance", "a plant with one disturbance input (D has one column)")
    return Scenario(
        name=r.string("name", "scenario"),
        duration_s=duration,
        x0=r.vector("x0", plant.n, default=np.zeros(plant.n)),
        u_ref=r.vector("u_ref", plant.m, default=np.ones(plant.m)),
        sensor_noise_std=r.vector("sensor_noise_std", plant.p, default=np.zeros(plant.p), lo=0.0),
        seed=r.integer("seed", 0, lo=0),
        disturbance=dist,
        faults=tuple(parse_fault(f, plant.m, duration) for f in r.tables("faults")),
    )


def _rates(r: TableReader) -> Rates:
    tel = r.number("telemetry_rate_hz", 250.0, lo=1.0, hi=10000.0)
    ap = r.number("autopilot_rate_hz", tel, lo=1.0, hi=100000.0)
    ratio = ap / tel
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise r.fail("autopilot_rate_hz", f"an integer multiple of telemetry_rate_hz = {tel}")
    return Rates(tel, ap, r.integer("plant_substeps", 4, lo=1, hi=1000))


def _ftc(r: TableReader, m: int) -> FtcSettings:
    gammas = r.vector("gammas", None, default=[1.0, 10.0], lo=1.0)
    return FtcSettings(
        gammas=tuple(float(g) for g in gammas),
        gamma=r.vector("gamma", m, default=[10.0] * m, lo=1.0),
        u_add_limit=r.vector("u_add_limit", m, default=[3.0] * m, lo=0.0),
        u_add_rate_limit_per_s=r.vector("u_add_rate_limit_per_s", m, default=[200.0] * m, lo=0.0),
        predictor_law=r.string("predictor_law", "slope", choices=("slope", "held")),
    )


def _synthesis(r: TableReader, plant: Plant) -> SynthesisSettings:
    s = SynthesisSettings(
        Q=r.weight("Q", plant.n) if r.has("Q") else 0.01 * np.eye(plant.n),
        R=r.weight("R", plant.p) if r.has("R") else 10.0 * np.eye(plant.p),
        alpha=r.number("alpha", 1.0, lo=0.0, lo_open=True),
        delta=r.number("delta", 0.1, lo=0.0, hi=1.0, lo_open=True),
        gamma=r.number("gamma", 10.0, lo=0.0, lo_open=True),
        kx_profile=r.string("kx_profile", "region", choices=("region", "paper12", "discrete")),
        region_decay_rad_s=r.number("region_decay_rad_s", 2.0, lo=0.0, lo_open=True),
        region_radius_rad_s=r.number("region_radius_rad_s", 30.0, lo=0.0, lo_open=True),
        region_damping_deg=r.number("region_damping_deg", 45.0, lo=0.0, hi=90.0, lo_open=True),
        k_iterations=r.integer("k_iterations", 25, lo=1, hi=200),
        max_gain_norm=r.number("max_gain_norm", 100.0, lo=0.0, lo_open=True),
        disk_center=r.number("disk_center", 0.0, lo=-1.0, hi=1.0),
        disk_radius=r.number("disk_radius", 0.99, lo=0.0, hi=1.0, lo_open=True),
        kx_max_norm=r.number("kx_max_norm", 40.0, lo=0.0, lo_open=True),
    )
    if abs(s.disk_center) + s.disk_radius >= 1.0:
        raise r.fail("disk_radius", f"a disk inside the unit circle (|disk_center| + disk_radius "
                                    f"< 1), got {abs(s.disk_center) + s.disk_radius:g}")
    return s


def detector_from_reader(r: TableReader, p: int) -> DetectorSettings:
    sigma_inv = r.matrix("sigma_inv", (p, p)) if r.has("sigma_inv") else None
    return DetectorSettings(
        window_s=r.number("window_s", 0.2, lo=0.0, lo_open=True),
        target_false_alarm_per_h=r.number("target_false_alarm_per_h", 1.0, lo=0.0, lo_open=True),
        clear_ratio=r.number("clear_ratio", 0.5, lo=0.0, hi=1.0, lo_open=True),
        clear_hold_s=r.number("clear_hold_s", 0.5, lo=0.0),
        raise_hold_s=r.number("raise_hold_s", 0.0, lo=0.0),
        threshold=r.number("threshold", 0.0, lo=0.0),
        sigma_inv=sigma_inv,
        calibration_runs=r.integer("calibration_runs", 32, lo=1, hi=100000),
        calibration_duration_s=r.number("calibration_duration_s", 300.0, lo=1.0),
        calibration_noise_std=r.vector("calibration_noise_std", p, default=[0.002] * p, lo=0.0),
        calibration_seed=r.integer("calibration_seed", 1000, lo=0),
        calibration_margin=r.number("calibration_margin", 0.25, lo=0.0),
        calibration_segment_s=r.number("calibration_segment_s", 10.0, lo=0.0, lo_open=True),
    )


def _merged(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: tables merge key by key, anything else is replaced
    (an array of tables such as ``[[scenario.faults]]`` too, as a whole)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def read_vehicle_toml(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A vehicle configuration's TOML with its ``extends`` chain applied.

    ``extends = "vtol.toml"`` names a base file, relative to the extending file's directory;
    the extending file's tables are merged onto it (see :func:`_merged`).
    """
    path = Path(path)
    data = read_toml(path)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: key 'extends': expected the path of a configuration file")
    base_path = path.parent / base
    key = base_path.resolve()
    if key in _seen or key == path.resolve():
        raise ConfigError(f"{path}: key 'extends': {base!r} extends itself (a cycle)")
    return _merged(read_vehicle_toml(base_path, (*_seen, path.resolve())), data)


def load_vehicle_config(path: str | Path) -> VehicleConfig:
    """Load and validate a vehicle configuration file (plant, rates, scenario, settings),
    with its ``extends`` chain (:func:`read_vehicle_toml`)."""
    data = read_vehicle_toml(path)
    return vehicle_config_from_mapping(data, str(path))


def vehicle_config_from_mapping(data: Mapping[str, Any], source: str) -> VehicleConfig:
    root = TableReader(data, source)
    plant = _plant(root.table("plant"))
    return VehicleConfig(
        source=source,
        plant=plant,
        rates=_rates(root.table("rates", required=False)),
        scenario=parse_scenario(root.table("scenario"), plant),
        ftc=_ftc(root.table("ftc", required=False), plant.m),
        synthesis=_synthesis(root.table("synthesis", required=False), plant),
        detector=detector_from_reader(root.table("detector", required=False), plant.p),
        raw=data,
    )
