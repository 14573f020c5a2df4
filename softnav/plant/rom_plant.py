"""The simulated robot on its own reduced model (``plant.model: rom``): a :class:`RobotPlant`.

Kinematics
----------
The tip pose at chamber pressures ``u`` (N,) kPa is the equilibrium of the plant's
hyper-reduced model (softnav.rom: POD + ECSW of the plant's FEM model, built by the
``truth_rom`` stage from its truth sweep), found by :class:`softnav.rom.model.ReducedNewton`
warm-started from the previous state (tangent predictor, cut-back). So the plant has a state
(the reduced coordinates q, hence a displacement field ``displacement()`` at every instant)
and physics between the grid points, instead of the RBF interpolant of
:class:`~softnav.plant.fem_plant.FemPlant`.

A new solve runs only when the pressures moved by more than ``tolerance_kpa`` in some
chamber since the last solved state; closer readings return that state's pose. The devices
call ``tip_pose`` from their request handlers (the tracker's GET_POSE), so a solve must not
hold up the device's tick. Two modes:

* ``blocking=True`` (tests, the fake-clock robot): ``tip_pose`` solves before it returns,
  so the pose is the reduced model's at ``u`` (to the tolerance);
* ``blocking=False`` (the real-time robot on a pty): the solve runs in a background thread
  of this plant (one request in flight, the newest pressures replacing older ones); until it
  finishes, ``tip_pose`` returns the last solved pose carried to ``u`` by its exact
  sensitivities, ``x(u) = x(u0) + dx/du (u - u0)`` (first order; the axis renormalised).
  The device thread never waits for a Newton solve.

:meth:`RomPlant.stats` gives the solve count, solve times (median, p95, max, ms), readings
served without a solve, readings served by the first-order carry and how far it carried
(kPa), and failed solves (the last good state is kept; the next request retries from rest).

Pressure-volume relation
------------------------
The P-V curve stays the truth sweep's tabulated single-chamber inflation (``FemPlant``'s
PCHIP curve, see :mod:`softnav.plant.fem_plant`): the reduced model would give chamber
volumes only through the full displacement of the chamber walls at every pump tick.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from .robot import RobotPlant, check_vector

__all__ = ["RomPlant"]

log = logging.getLogger(__name__)


class RomPlant:
    """Tip pose from the plant's reduced model; P-V from ``pv`` (see module docstring).

    Parameters
    ----------
    rom : softnav.rom.model.ReducedModel
        The plant's reduced model (``softnav.stages.rom.load_rom`` of its config).
    solver : softnav.config.Solver
        Newton tolerances of the plant's config.
    pv : RobotPlant
        Gives ``volume_from_pressure`` / ``pressure_from_volume`` (the truth sweep's FemPlant).
    tolerance_kpa : float
        Largest pressure change (any chamber) served from the last solved state.
    blocking : bool
        Solve inside ``tip_pose`` (True) or in this plant's background thread (False).
    """

    def __init__(self, rom, solver, pv: RobotPlant, tolerance_kpa: float = 0.05, blocking: bool = True) -> None:
        from softnav.rom.model import ReducedNewton

        if not (np.isfinite(tolerance_kpa) and tolerance_kpa >= 0):
            raise ValueError(f"tolerance_kpa must be finite and >= 0, got {tolerance_kpa}")
        self.rom, self.solver, self.pv = rom, solver, pv
        self.n_chambers = int(rom.n_chambers)
        self.tolerance_kpa = float(tolerance_kpa)
        self.blocking = bool(blocking)
        #: sha256 of the rom.h5 this plant's model came from (set by its loader; track.h5 records it)
        self.source_sha256 = ""
        self._newton = ReducedNewton(rom, solver)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._request: np.ndarray | None = None
        self._stop = False
        self._solve_s: list[float] = []
        self._served, self._carried, self._failures = 0, 0, 0
        self._carry_kpa = 0.0
        self._state = self._solve(np.zeros(self.n_chambers))  # rest under gravity
        if self._state is None:
            raise ValueError("the reduced model does not converge at rest (0 kPa)")
        self._thread: threading.Thread | None = None
        if not self.blocking:
            self._thread = threading.Thread(target=self._serve, name="softnav-rom-plant", daemon=True)
            self._thread.start()

    # ---- RobotPlant
    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) at chamber pressures ``p`` (N,) kPa."""
        u = check_vector(p, self.n_chambers, "p")
        with self._lock:
            at, pos, axis, dpos, daxis = self._state
            du = u - at
            if float(np.max(np.abs(du))) <= self.tolerance_kpa:
                self._served += 1
                return pos.copy(), axis.copy()
            if not self.blocking:
                self._request = u.copy()
                self._wake.notify()
                self._carried += 1
                self._carry_kpa = max(self._carry_kpa, float(np.max(np.abs(du))))
                a = axis + daxis @ du
                return pos + dpos @ du, a / np.linalg.norm(a)
        state = self._solve(u)
        with self._lock:
            if state is not None:
                self._state = state
            return self._state[1].copy(), self._state[2].copy()

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Displaced volumes (N,) mm^3 at pressures ``p`` (N,) kPa: the truth sweep's P-V curve."""
        return self.pv.volume_from_pressure(p)

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Chamber pressures (N,) kPa for displaced volumes ``v`` (N,) mm^3 (the inverse)."""
        return self.pv.pressure_from_volume(v)

    # ---- state and statistics
    @property
    def solved_pressure(self) -> np.ndarray:
        """(N,) kPa of the last solved state."""
        with self._lock:
            return self._state[0].copy()

    def displacement(self) -> np.ndarray:
        """The displacement field (n_nodes, 3) mm of the last solved state."""
        with self._lock:
            q = self._q.copy()
        return self.rom.displacement(q)

    def stats(self) -> dict:
        """Solves and their times (ms), readings served without a solve or carried to first
        order (non-blocking), the largest carry (kPa), failed solves."""
        with self._lock:
            t = np.asarray(self._solve_s) * 1e3
            served, carried, failures, carry = self._served, self._carried, self._failures, self._carry_kpa
        q = (lambda f: float(f(t))) if t.size else (lambda f: float("nan"))
        return {
            "solves": int(t.size),
            "solve_median_ms": q(np.median),
            "solve_p95_ms": q(lambda x: np.percentile(x, 95)),
            "solve_max_ms": q(np.max),
            "served_unsolved": served,
            "carried": carried,
            "carry_max_kpa": carry,
            "failures": failures,
            "tolerance_kpa": self.tolerance_kpa,
            "blocking": self.blocking,
        }

    def close(self) -> None:
        """Stop the background solver (non-blocking mode); idempotent."""
        with self._lock:
            self._stop = True
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> "RomPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals
    def _solve(self, u: np.ndarray):
        """Warm-started reduced solve at ``u``; on failure one retry from rest. Returns the
        state (u, position, axis, dpos_du, daxis_du) or None (the failure is counted)."""
        from softnav.rom.model import ReducedNewton

        t0 = time.perf_counter()
        res = self._newton.solve(u, with_sensitivity=True)
        if not res.converged:
            self._newton = ReducedNewton(self.rom, self.solver)
            res = self._newton.solve(u, with_sensitivity=True)
        dt = time.perf_counter() - t0
        with self._lock:
            self._solve_s.append(dt)
            if not res.converged:
                self._failures += 1
                log.warning("rom plant: no reduced equilibrium at %s kPa (%s)", u.tolist(), res.message)
                self._newton = ReducedNewton(self.rom, self.solver)
                return None
            self._q = res.q.copy()
        assert res.pose is not None and res.dpos_du is not None and res.daxis_du is not None
        return (u.copy(), res.pose.position_mm.copy(), res.pose.axis.copy(), res.dpos_du, res.daxis_du)

    def _serve(self) -> None:
        while True:
            with self._lock:
                while self._request is None and not self._stop:
                    self._wake.wait()
                if self._stop or self._request is None:
                    return
                u, self._request = self._request, None
            state = self._solve(u)
            if state is not None:
                with self._lock:
                    self._state = state
