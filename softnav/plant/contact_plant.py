"""The simulated robot in contact with the cavity wall (``plant.contact: true``): a
:class:`RobotPlant` that solves its own full FEM model at every new state.

Kinematics
----------
The tip pose at chamber pressures ``u`` (N,) kPa is the equilibrium of the plant config's
FEM model (:func:`softnav.plant.fem_plant.plant_config`: its robot, solver and gravity)
with two extra terms (:mod:`softnav.fem.loads`): the tip load (``plant.tip_load``: its
force and payload from ``start_s`` on, a dead force on the tip face) and the contact of
the body's outer surface with the cavity wall (:class:`softnav.fem.contact.Contact`,
augmented Lagrangian, deepest penetration below ``PENETRATION_TOL_MM``). Each new state
is solved warm from the last one (its displacement and contact multipliers) in one load
step, with the solver's cut-back; a failed solve is retried from rest, and the last good
state is kept if that fails too.

A new solve runs when the pressures moved by more than ``tolerance_kpa`` in some chamber
since the last solved state, or the tip force changed; closer readings return that state.
The solve blocks the caller (the tracker's GET_POSE), which only the fake clock affords:
the track stage refuses ``plant.contact`` with ``track.realtime`` (a full FEM solve of the
ci robot takes 0.1-0.5 s warm, against a 20 ms control period).

The true loads of the last solved state, base frame: :meth:`ContactPlant.tip_force_n` and
:meth:`ContactPlant.contact_force_n` (the resultant of the wall's nodal forces), what the
track log records as ``true_tip_force_n`` and ``true_contact_force_n``.

Pressure-volume relation: the truth sweep's tabulated single-chamber inflation (``pv``,
the truth sweep's :class:`~softnav.plant.fem_plant.FemPlant`), as for the rom plant.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from softnav.fem.contact import Contact, ContactState, solve_with_contact
from softnav.fem.loads import TipLoad
from softnav.fem.model import Model
from softnav.fem.solve import Newton, reset_to_rest

from .robot import RobotPlant, check_vector

__all__ = ["SOLVE_TOLERANCE_KPA", "ContactPlant"]

log = logging.getLogger(__name__)

#: the largest pressure change (kPa, any chamber) served from the last solved state: the
#: pump's sensor noise (plant.sensor_noise_kpa's default), as plant.rom_tolerance_kpa
SOLVE_TOLERANCE_KPA = 0.05


class ContactPlant:
    """Tip pose from the plant's own FEM model with the tip load and the cavity wall.

    Parameters
    ----------
    model : softnav.fem.model.Model
        The plant's FEM model (without extra terms).
    wall
        A wall of :mod:`softnav.fem.contact` (the cavity's: sphere or mesh), robot base frame.
    pv : RobotPlant
        Gives ``volume_from_pressure`` / ``pressure_from_volume`` (the truth sweep's FemPlant).
    tolerance_kpa : float
        Largest pressure change (any chamber) served from the last solved state.
    """

    def __init__(self, model: Model, wall, pv: RobotPlant, tolerance_kpa: float = SOLVE_TOLERANCE_KPA) -> None:
        if model.terms:
            raise ValueError("the contact plant's model must come without extra terms (it adds its own)")
        self.model, self.pv = model, pv
        self.n_chambers = int(model.mesh.n_chambers)
        self.tolerance_kpa = float(tolerance_kpa)
        self.tip = TipLoad(model, np.zeros(3))
        self.contact = Contact(model, wall)
        model.terms += [self.tip, self.contact]
        self._newton = Newton(model)
        self._force, self._start_s = np.zeros(3), 0.0
        self._clock: Callable[[], float] = time.monotonic
        self._t0 = 0.0
        self._solve_s: list[float] = []
        self._iterations: list[int] = []
        self._served, self._failures = 0, 0
        self._at = np.full(self.n_chambers, np.nan)
        self._pose: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.array([0.0, 0.0, 1.0]))
        self._state: ContactState = self.contact.state(model)
        if not self._solve(np.zeros(self.n_chambers), increments=None):  # rest under gravity
            raise ValueError("the contact plant's model does not converge at rest (0 kPa) in the cavity")

    @classmethod
    def from_config(cls, plant_cfg, wall, pv: RobotPlant) -> "ContactPlant":
        """The plant of ``plant_cfg`` (:func:`softnav.plant.fem_plant.plant_config` of a run's
        config): its robot's mesh and model, its solver, in contact with ``wall``."""
        from softnav.mesh.build import build_mesh

        model = Model.build(build_mesh(plant_cfg.robot), plant_cfg.robot, plant_cfg.solver)
        return cls(model, wall, pv)

    # ---- the load
    def apply_tip_load(self, force_n, start_s: float, clock: Callable[[], float]) -> None:
        """A force ``force_n`` (3,) N on the tip face from ``start_s`` s after now (``clock``) on."""
        f = np.asarray(force_n, float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"force_n: expected 3 finite numbers (N), got {force_n!r}")
        self._force, self._start_s, self._clock = f, float(start_s), clock
        self._t0 = clock()

    def tip_force_n(self) -> np.ndarray:
        """(3,) N: the force on the tip now."""
        return self._force.copy() if self._clock() - self._t0 >= self._start_s else np.zeros(3)

    def contact_force_n(self) -> np.ndarray:
        """(3,) N: the wall's resultant force on the body in the last solved state."""
        return self._state.total_force_n

    @property
    def contact_state(self) -> ContactState:
        """Gaps and nodal wall forces of the last solved state."""
        return self._state

    # ---- RobotPlant
    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) at chamber pressures ``p`` (N,) kPa."""
        u = check_vector(p, self.n_chambers, "p")
        f = self.tip_force_n()
        if float(np.max(np.abs(u - self._at))) <= self.tolerance_kpa and np.array_equal(f, self.tip.force_n):
            self._served += 1
        else:
            self.tip.force_n = f
            self._solve(u)
        return self._pose[0].copy(), self._pose[1].copy()

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Displaced volumes (N,) mm^3 at pressures ``p`` (N,) kPa: the truth sweep's P-V curve."""
        return self.pv.volume_from_pressure(p)

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Chamber pressures (N,) kPa for displaced volumes ``v`` (N,) mm^3 (the inverse)."""
        return self.pv.pressure_from_volume(v)

    def displacement(self) -> np.ndarray:
        """The displacement field (n_nodes, 3) mm of the last solved state."""
        return self.model.u.copy()

    # ---- statistics
    #: the prefix of :meth:`stats`' keys in track.h5's attributes
    stats_prefix = "plant_contact_"

    def stats(self) -> dict:
        """Solves, their times (ms) and Newton iterations, readings served without a solve,
        failed solves."""
        t = np.asarray(self._solve_s) * 1e3
        q = (lambda f: float(f(t))) if t.size else (lambda f: float("nan"))
        return {
            "model": "full FEM on the fake clock",
            "solves": int(t.size),
            "solve_median_ms": q(np.median),
            "solve_p95_ms": q(lambda x: np.percentile(x, 95)),
            "solve_max_ms": q(np.max),
            "newton_iterations_median": float(np.median(self._iterations)) if self._iterations else float("nan"),
            "served_unsolved": self._served,
            "failures": self._failures,
            "tolerance_kpa": self.tolerance_kpa,
        }

    # ---- internals
    def _solve(self, u: np.ndarray, increments: int | None = 1) -> bool:
        """Solve at ``u`` warm (in ``increments`` load steps), else from rest; keep the last
        good state on failure."""
        t0 = time.perf_counter()
        ck, lam = self.model.checkpoint(), self.contact.lam.copy()
        res = solve_with_contact(self._newton, self.contact, u, with_sensitivity=False, increments=increments)
        if not res.converged and np.all(np.isfinite(self._at)):
            log.debug("contact plant: warm solve at %s kPa failed (%s); from rest", u.tolist(), res.message)
            reset_to_rest(self.model)
            self.contact.lam[:] = 0.0
            self._newton = Newton(self.model)
            res = solve_with_contact(self._newton, self.contact, u, with_sensitivity=False)
        self._solve_s.append(time.perf_counter() - t0)
        self._iterations.append(res.newton_iterations)
        if not res.converged:
            self._failures += 1
            if not np.all(np.isfinite(self._at)):
                return False
            log.warning("contact plant: no equilibrium at %s kPa (%s); keeping the last state", u.tolist(), res.message)
            self.model.restore(ck)
            self.contact.lam = lam
            self._newton = Newton(self.model)
            self._newton.p_kpa, self._newton.gscale = self._at.copy(), 1.0
            return False
        assert res.pose is not None
        self._at = u.copy()
        self._pose = (res.pose.position_mm.copy(), res.pose.axis.copy())
        self._state = self.contact.state(self.model)
        return True
