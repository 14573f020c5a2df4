"""The online Jacobian (``controller.jacobian: online``): the reduced model of the
controller's own sweep (rom.h5, softnav.rom) solved at every control step.

At each step the controller asks for the tip sensitivities at the current chamber pressures
``u``; :class:`OnlineRomSensitivities` solves the reduced model there, warm-started from the
previous step's state (:class:`softnav.rom.model.ReducedNewton`: tangent predictor, one
load step, cut-back), and returns its exact sensitivities ``dpos_du, daxis_du`` (robot
frame). The controller projects them into the virtual camera frame exactly as
``jacobian: analytic`` projects the sweep's interpolated sensitivities
(:func:`softnav.control.jacobian.analytic_jacobian`): no table neighbours are used.

A step whose reduced solve fails keeps the last good sensitivities (and the next solve
starts from rest); before any success it returns None and the controller falls back to the
table's sensitivities (when the table has them). ``stats()`` gives the solve times.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

__all__ = ["OnlineRomSensitivities"]

log = logging.getLogger(__name__)


class OnlineRomSensitivities:
    """``provider(u) -> (dpos_du (3, N), daxis_du (3, N)) | None`` from a reduced solve at ``u``.

    Parameters
    ----------
    rom : softnav.rom.model.ReducedModel
    solver : softnav.config.Solver
        Newton tolerances (the controller's config).
    """

    def __init__(self, rom, solver) -> None:
        self.rom, self.solver = rom, solver
        self._newton = rom.newton(solver)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._solve_s: list[float] = []
        self._iterations: list[int] = []
        self._failures = 0
        rest = self._newton.solve(np.zeros(rom.n_chambers))  # the warm start of the first step
        if not rest.converged:
            raise ValueError(f"the reduced model does not converge at rest (0 kPa): {rest.message}")

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        u = np.asarray(u, float)
        if u.shape != (self.rom.n_chambers,):
            raise ValueError(f"u must have shape ({self.rom.n_chambers},), got {u.shape}")
        t0 = time.perf_counter()
        res = self._newton.solve(u, with_sensitivity=True)
        self._solve_s.append(time.perf_counter() - t0)
        self._iterations.append(int(res.newton_iterations))
        if not res.converged or res.dpos_du is None or res.daxis_du is None:
            self._failures += 1
            log.warning("online Jacobian: no reduced equilibrium at %s kPa (%s)", u.tolist(), res.message)
            self._newton.reset()  # the next step starts from rest
            return self._last
        self._last = (res.dpos_du, res.daxis_du)
        return self._last

    def stats(self) -> dict[str, Any]:
        """Solves, their wall time (median, p95, max, ms), mean Newton iterations, failures."""
        t = np.asarray(self._solve_s) * 1e3
        if t.size == 0:
            nan = float("nan")
            return {"solves": 0, "solve_median_ms": nan, "solve_p95_ms": nan, "solve_max_ms": nan,
                    "mean_iterations": nan, "failures": 0}  # fmt: skip
        return {
            "solves": int(t.size),
            "solve_median_ms": float(np.median(t)),
            "solve_p95_ms": float(np.percentile(t, 95)),
            "solve_max_ms": float(t.max()),
            "mean_iterations": float(np.mean(self._iterations)),
            "failures": self._failures,
        }
