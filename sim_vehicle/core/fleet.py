"""Several simulated vehicles in one process, their dynamics stepped in one batched call.

This is how ArduPilot and PX4 run multi-vehicle SITL: one physics step for every vehicle,
each vehicle with its own identity. Here every :class:`~sim_vehicle.core.vehicle.Vehicle` keeps
everything of its own (sysid, parameters, armed faults, noise stream, correction guard and
watchdog, message intervals); only the state of the plant lives in one (N, n) array, and the
interval maps that advance it are shared.

Invariants
----------
* Pure: no socket, no clock. The adapter (:mod:`sim_vehicle.fleet`) decides when to step.
* A vehicle sees its own row only: its faults, its guard and its noise enter that row and
  nothing else, so a fault injected on one vehicle cannot reach another.
* :meth:`Fleet.step` advances the vehicles it is given, together; a vehicle left out (holding,
  at its end) keeps its state. The arithmetic of a row does not depend on the other rows
  beyond rounding (the interval maps are the same; only the matrix product is batched).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from ftc_common.config import VehicleConfig
from ftc_common.errors import ConfigError
from ftc_common.model.closed_loop import VehicleDynamics
from ftc_common.model.discrete import reference
from ftc_common.model.gains import GainSet
from sim_vehicle.core.vehicle import Vehicle, VehicleSettings

__all__ = ["Fleet", "RowDynamics", "fleet_settings"]

MAX_FLEET = 255
"""Vehicles one process may host: each needs a sysid of its own, in 1..255."""


class RowDynamics:
    """One vehicle's view of the fleet's batched dynamics, with the interface a
    :class:`~sim_vehicle.core.vehicle.Vehicle` uses (``x``, ``u_mean``, ``output``,
    ``n_sub``, ``advance``)."""

    def __init__(self, batch: VehicleDynamics, row: int) -> None:
        self._batch = batch
        self._row = row
        self._rows = np.array([row], dtype=np.intp)
        self.n_sub = batch.n_sub
        self.dt_s = batch.dt_s

    @property
    def x(self) -> NDArray[np.float64]:
        """(1, n): a view of this vehicle's row of the state."""
        return self._batch.x[self._row : self._row + 1]

    @property
    def u_mean(self) -> NDArray[np.float64]:
        """(1, m): the mean commanded input over the last interval."""
        return self._batch.u_mean[self._row : self._row + 1]

    def output(self) -> NDArray[np.float64]:
        """y = C x, (1, p), noise-free."""
        return self.x @ self._batch.plant.C.T

    def advance(
        self,
        u_add: NDArray[np.float64],
        fw: NDArray[np.float64],
        f3: NDArray[np.float64],
    ) -> None:
        """Advance this row alone (a vehicle stepped outside the fleet's batch)."""
        self._batch.advance_rows(self._rows, u_add, fw, f3)


def fleet_settings(
    base: VehicleSettings, size: int, seed: int
) -> list[VehicleSettings]:
    """The settings of vehicles 0..size-1: sysid ``base.sysid + i``, noise seed ``seed + i``,
    the rest as ``base``.

    Raises
    ------
    ConfigError
        If ``size`` is not in 1..255, or the sysids would leave 1..255.
    """
    if (
        isinstance(size, bool)
        or not isinstance(size, int)
        or not 1 <= size <= MAX_FLEET
    ):
        raise ConfigError(f"--fleet: expected 1..{MAX_FLEET} vehicles, got {size!r}")
    last = base.sysid + size - 1
    if not 1 <= base.sysid or last > 255:
        raise ConfigError(
            f"--fleet {size} from --sysid {base.sysid}: sysids "
            f"{base.sysid}..{last} leave 1..255"
        )
    return [
        VehicleSettings(
            sysid=base.sysid + i,
            compid=base.compid,
            lockstep=base.lockstep,
            hold=base.hold,
            signing_required=base.signing_required,
            allow_unsigned_read=base.allow_unsigned_read,
            seed=seed + i,
            duration_s=base.duration_s,
            scenario_faults=base.scenario_faults,
        )
        for i in range(size)
    ]


class Fleet:
    """N vehicles of one configuration and gain set, stepped together.

    Parameters
    ----------
    config, gains : shared by every vehicle (the plant, rates and autopilot must be one for
        the dynamics to be batched).
    settings : one per vehicle (see :func:`fleet_settings`); sysids must be distinct.
    """

    def __init__(
        self, config: VehicleConfig, gains: GainSet, settings: Sequence[VehicleSettings]
    ) -> None:
        sysids = [s.sysid for s in settings]
        if len(set(sysids)) != len(sysids):
            raise ConfigError(f"fleet: sysids {sysids} are not distinct")
        plant, sc = config.plant, config.scenario
        self.dynamics = VehicleDynamics(
            plant,
            gains.Kx,
            gains.Kr,
            reference(plant, sc.u_ref),
            config.rates,
            gains.autopilot,
            np.repeat(sc.x0[None], len(settings), axis=0),
        )
        self.vehicles = [
            Vehicle(config, gains, s, dynamics=RowDynamics(self.dynamics, i))  # type: ignore[arg-type]
            for i, s in enumerate(settings)
        ]
        self._K = plant.m + plant.D.shape[1]

    def __len__(self) -> int:
        return len(self.vehicles)

    def step(self, rows: Sequence[int]) -> None:
        """Advance vehicles ``rows`` (distinct indices) one interval each, in one batched call
        of the dynamics; each then measures its next sample."""
        if not rows:
            return
        vs = [self.vehicles[i] for i in rows]
        inputs = [v.interval_inputs() for v in vs]
        u_add = np.array([u for u, _, _ in inputs])
        fw = np.concatenate([fw for _, fw, _ in inputs], axis=0)
        f3 = np.concatenate([f3 for _, _, f3 in inputs])
        self.dynamics.advance_rows(np.asarray(rows, dtype=np.intp), u_add, fw, f3)
        for v, u in zip(vs, u_add):
            v.advanced(u.copy())
