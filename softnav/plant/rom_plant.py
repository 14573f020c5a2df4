"""The simulated robot on its own reduced model (``plant.model: rom``): a :class:`RobotPlant`.

Kinematics
----------
The tip pose at chamber pressures ``u`` (N,) kPa is the equilibrium of the plant's
hyper-reduced model (softnav.rom: POD + ECSW of the plant's FEM model, built by the
``truth_rom`` stage from its truth sweep), found by :class:`softnav.rom.model.ReducedNewton`
warm-started from the previous state (tangent predictor, cut-back). So the plant has a state
(the reduced coordinates q, hence a displacement field ``displacement()`` at every instant)
and physics between the grid points, instead of the table interpolant of
:class:`~softnav.plant.fem_plant.FemPlant`.

A new solve runs only when the pressures moved by more than ``tolerance_kpa`` in some
chamber since the last solved state; closer readings return that state's pose. The devices
call ``tip_pose`` from their request handlers (the tracker's GET_POSE), so a solve must not
hold up the device's tick. Two modes:

* ``blocking=True`` (tests, the fake-clock robot): ``tip_pose`` solves before it returns,
  so the pose is the reduced model's at ``u`` (to the tolerance);
* ``blocking=False`` (the real-time robot on a pty): the solves run in a solver process of
  this plant (spawned with one BLAS thread, as the fem_async baseline; a thread of the
  device's own process would hold the GIL through the Python parts of every Newton
  iteration: measured on the ci loop, the device's largest tick gap grew from 6 to 25 ms).
  One request is in flight at a time, always the newest pressures; until its result
  arrives, ``tip_pose`` returns the last solved pose carried to ``u`` by its exact
  sensitivities, ``x(u) = x(u0) + dx/du (u - u0)`` (first order; the axis renormalised).
  The device never waits for a Newton solve; the tracker's tick hands the plant the body
  pressures every tick (``prefetch``), so the state follows them between readings.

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
from pathlib import Path
from typing import Any

import numpy as np

from .robot import RobotPlant, check_vector

__all__ = ["RomPlant"]

log = logging.getLogger(__name__)


#: carry distances (kPa) whose exceedances the plant counts (stats: carried_beyond_*_kpa)
CARRY_BANDS_KPA = (1.0, 4.0)


class RomPlant:
    """Tip pose from the plant's reduced model; P-V from ``pv`` (see module docstring).

    Parameters
    ----------
    rom : softnav.rom.model.ReducedModel
        The plant's reduced model (``softnav.rom.load.load_rom`` of its config).
    solver : softnav.config.Solver
        Newton tolerances of the plant's config.
    pv : RobotPlant
        Gives ``volume_from_pressure`` / ``pressure_from_volume`` (the truth sweep's FemPlant).
    tolerance_kpa : float
        Largest pressure change (any chamber) served from the last solved state.
    process : (config JSON, rom.h5 path), optional
        Solve in a spawned process that loads this reduced model (non-blocking mode, see
        :meth:`from_file`); None: solve inside ``tip_pose`` (blocking).
    """

    def __init__(
        self, rom, solver, pv: RobotPlant, tolerance_kpa: float = 0.05, process: tuple[str, str] | None = None
    ) -> None:
        if not (np.isfinite(tolerance_kpa) and tolerance_kpa >= 0):
            raise ValueError(f"tolerance_kpa must be finite and >= 0, got {tolerance_kpa}")
        self.rom, self.solver, self.pv = rom, solver, pv
        self.n_chambers = int(rom.n_chambers)
        self.tolerance_kpa = float(tolerance_kpa)
        self.blocking = process is None
        #: sha256 of the rom.h5 this plant's model came from (set by its loader; track.h5 records it)
        self.source_sha256 = ""
        self._newton = rom.newton(solver)
        self._lock = threading.RLock()
        self._solve_s: list[float] = []
        self._served, self._carried, self._failures = 0, 0, 0
        self._carry_kpa = 0.0
        #: readings carried farther than CARRY_BANDS_KPA (first-order error measured on the
        #: paper plant, studies/rom_plant_carry.py: max 0.09 mm up to 1 kPa, 0.49 mm at
        #: 1-2, 1.9 mm at 2-4, 5.5 mm at 4-8 kPa)
        self._carried_beyond = [0] * len(CARRY_BANDS_KPA)
        self._busy = False
        self._proc: Any = None  # the solver process (non-blocking mode)
        self._q = np.zeros(rom.n)
        state = _solve(self._newton, np.zeros(self.n_chambers))  # rest under gravity
        if state is None:
            raise ValueError("the reduced model does not converge at rest (0 kPa)")
        self._state, self._q = state[:5], state[5]
        if process is not None:
            self._start(*process)

    @classmethod
    def from_file(cls, cfg, rom_path, pv: RobotPlant, tolerance_kpa: float, blocking: bool) -> "RomPlant":
        """The plant of ``cfg`` (the plant's config) on the reduced model at ``rom_path``;
        ``blocking`` False: solved in a spawned process (close the plant when done)."""
        from softnav.config import Config
        from softnav.rom.load import load_rom

        rom, _, _ = load_rom(cfg, Path(rom_path))
        process = None
        if not blocking:
            process = (Config.model_validate(cfg.model_dump()).model_dump_json(), str(rom_path))
        return cls(rom, cfg.solver, pv, tolerance_kpa, process)

    @property
    def samples(self) -> dict:
        """The truth sweep's samples (those of ``pv``, the plant the P-V curve comes from): the
        tip compliance through which ``plant.tip_load`` moves this plant's free pose
        (:func:`softnav.plant.loads.loaded_plant`)."""
        return getattr(self.pv, "samples", {})

    # ---- RobotPlant
    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) at chamber pressures ``p`` (N,) kPa."""
        u = check_vector(p, self.n_chambers, "p")
        with self._lock:
            self._collect()
            at, pos, axis, dpos, daxis = self._state
            du = u - at
            if float(np.max(np.abs(du))) <= self.tolerance_kpa:
                self._served += 1
                return pos.copy(), axis.copy()
            if not self.blocking:
                self._post(u)
                self._carried += 1
                far = float(np.max(np.abs(du)))
                self._carry_kpa = max(self._carry_kpa, far)
                for i, band in enumerate(CARRY_BANDS_KPA):
                    self._carried_beyond[i] += far > band
                a = axis + daxis @ du
                return pos + dpos @ du, a / np.linalg.norm(a)
            t0 = time.perf_counter()
            state = _solve(self._newton, u)
            self._record(state, time.perf_counter() - t0, u)
            return self._state[1].copy(), self._state[2].copy()

    def prefetch(self, p: np.ndarray) -> None:
        """The body pressures now (the tracker's tick): in non-blocking mode, post them to the
        solver process if they moved beyond the tolerance, so the state follows the
        pressures between readings; never waits (no-op when blocking)."""
        if self.blocking:
            return
        u = check_vector(p, self.n_chambers, "p")
        with self._lock:
            self._collect()
            if float(np.max(np.abs(u - self._state[0]))) > self.tolerance_kpa:
                self._post(u)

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
        """Solves and their times (ms, measured where they ran), readings served without a
        solve or carried to first order (non-blocking), the largest carry (kPa), failed solves."""
        with self._lock:
            self._collect()
            t = np.asarray(self._solve_s) * 1e3
            served, carried, failures, carry = self._served, self._carried, self._failures, self._carry_kpa
            beyond = list(self._carried_beyond)
        q = (lambda f: float(f(t))) if t.size else (lambda f: float("nan"))
        return {
            "solves": int(t.size),
            "solve_median_ms": q(np.median),
            "solve_p95_ms": q(lambda x: np.percentile(x, 95)),
            "solve_max_ms": q(np.max),
            "served_unsolved": served,
            "carried": carried,
            "carry_max_kpa": carry,
            **{f"carried_beyond_{b:g}_kpa": n for b, n in zip(CARRY_BANDS_KPA, beyond)},
            "failures": failures,
            "tolerance_kpa": self.tolerance_kpa,
            "blocking": self.blocking,
        }

    def close(self) -> None:
        """Stop the solver process (non-blocking mode); idempotent."""
        from softnav.sweep.executors import stop_solver_process

        with self._lock:
            proc, self._proc = self._proc, None
        if proc is not None:
            stop_solver_process(proc, self._conn)

    def __enter__(self) -> "RomPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals
    def _record(self, state, seconds: float, u: np.ndarray) -> None:
        self._solve_s.append(seconds)
        if state is None:
            self._failures += 1
            log.warning("rom plant: no reduced equilibrium at %s kPa; keeping the last state", u.tolist())
            return
        self._state, self._q = state[:5], state[5]

    def _start(self, config_json: str, rom_path: str, start_timeout_s: float = 120.0) -> None:
        from softnav.sweep.executors import start_solver_process

        self._proc, self._conn, _ = start_solver_process(  # its first message: "ready"
            _serve,
            (config_json, rom_path),
            "softnav-rom-plant",
            "the rom plant's solver process",
            start_timeout_s,
            error=ValueError,
        )

    def _post(self, u: np.ndarray) -> None:
        if not self._busy and self._proc is not None:
            self._conn.send(u)
            self._busy = True

    def _collect(self) -> None:
        if self._proc is None:
            return
        while self._conn.poll():
            kind, u, state, seconds = self._conn.recv()
            self._busy = False
            self._record(state if kind == "result" else None, seconds, u)


def _solve(newton, u: np.ndarray):
    """Warm-started reduced solve at ``u`` with ``newton``; on failure one retry from rest
    (``newton`` is reset in place). Returns (u, position, axis, dpos_du, daxis_du, q) or None."""
    res = newton.solve(u, with_sensitivity=True)
    if not res.converged:
        newton.reset()
        res = newton.solve(u, with_sensitivity=True)
    if not res.converged:
        newton.reset()
        return None
    assert res.pose is not None and res.dpos_du is not None and res.daxis_du is not None
    return (u.copy(), res.pose.position_mm.copy(), res.pose.axis.copy(), res.dpos_du, res.daxis_du, res.q.copy())


def _serve(conn, config_json: str, rom_path: str) -> None:  # pragma: no cover - the spawned process
    """The solver process: solve the newest requested pressures, warm-started, until told to stop."""
    from softnav.config import Config
    from softnav.rom.load import load_rom
    from softnav.sweep.executors import lower_priority, newest_request

    lower_priority()  # the loop and the device tick come first
    cfg = Config.model_validate_json(config_json)
    rom, _, _ = load_rom(cfg, Path(rom_path))
    newton = rom.newton(cfg.solver)
    _solve(newton, np.zeros(rom.n_chambers))
    conn.send(("ready", None, None, 0.0))
    while (msg := newest_request(conn)) is not None:
        u = np.asarray(msg, float)
        t0 = time.perf_counter()
        state = _solve(newton, u)
        conn.send(("result" if state is not None else "failed", u, state, time.perf_counter() - t0))
