"""A force on the simulated robot's tip (``plant.tip_load``): its truth sweep's exact tip
compliance moves the free pose, x = x0(u) + C(u) f, n = (n0(u) + D(u) f) / |...|, with
C = dpos_df, D = daxis_df interpolated at the pressures (inverse-distance weights of the
nearest samples, as the controller's :func:`softnav.control.jacobian.interpolate_compliance`).
First order in f: for the ci robot's 20 mN (~1 mm) a further 2 mN is predicted to 0.2 %
(tests/verification/test_loads.py). The force acts from ``start_s`` after the plant's clock
started (the run's start) on."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["LoadedPlant", "loaded_plant", "tip_force_n"]

#: samples blended by the compliance interpolation
NEIGHBOURS = 4


class LoadedPlant:
    """``body`` (a RobotPlant) under a tip force ``force_n`` (3,) N from ``start_s`` on;
    ``samples`` (``pressure_kpa`` (M, N), ``dpos_df``, ``daxis_df`` (M, 3, 3)) its compliance."""

    def __init__(self, body, samples: dict, force_n, start_s: float, clock: Callable[[], float]) -> None:
        if samples.get("dpos_df") is None or samples.get("daxis_df") is None:
            raise ValueError("plant.tip_load needs a truth sweep with the tip compliance (dpos_df, daxis_df)")
        ok = np.asarray(samples["converged"], bool) & np.isfinite(samples["dpos_df"]).all(axis=(1, 2))
        self.body, self.n_chambers = body, body.n_chambers
        self._u = np.asarray(samples["pressure_kpa"], float)[ok]
        self._C = np.asarray(samples["dpos_df"], float)[ok]
        self._D = np.asarray(samples["daxis_df"], float)[ok]
        self._tree = cKDTree(self._u)
        self.force, self.start_s, self.clock = np.asarray(force_n, float), float(start_s), clock
        self.t0 = clock()

    def __getattr__(self, name):  # the rest of RobotPlant (volumes, upper_kpa, prefetch, ...)
        return getattr(self.body, name)

    def tip_force_n(self) -> np.ndarray:
        """(3,) N: the force on the tip now."""
        return self.force.copy() if self.clock() - self.t0 >= self.start_s else np.zeros(3)

    def compliance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(C, D) (3, 3) each at pressures ``p``."""
        k = min(NEIGHBOURS, len(self._u))
        d, i = self._tree.query(np.asarray(p, float), k=k)
        d, i = np.atleast_1d(d), np.atleast_1d(i)
        w = np.zeros(k)
        if d[0] < 1e-12:
            w[0] = 1.0
        else:
            w = d**-2.0 / np.sum(d**-2.0)
        return np.tensordot(w, self._C[i], axes=1), np.tensordot(w, self._D[i], axes=1)

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The loaded tip position (3,) mm and unit axis (3,) at ``p`` (N,) kPa."""
        x, n = self.body.tip_pose(p)
        f = self.tip_force_n()
        if not f.any():
            return x, n
        C, D = self.compliance(p)
        m = n + D @ f
        return x + C @ f, m / np.linalg.norm(m)


def tip_force_n(cfg) -> np.ndarray:
    """(3,) N: ``cfg.plant.tip_load``'s force plus its payload's weight (``mass_g`` g along the
    plant config's gravity, :func:`softnav.plant.fem_plant.plant_config`); zero without a load."""
    from .fem_plant import plant_config

    load = cfg.plant.tip_load
    if load is None:
        return np.zeros(3)
    f = np.asarray(load.force_n, float)
    solver = plant_config(cfg).solver
    if load.mass_g > 0 and solver.gravity_m_s2 > 0:
        g = np.asarray(solver.gravity_direction, float)
        f = f + load.mass_g * 1e-3 * solver.gravity_m_s2 * g / np.linalg.norm(g)
    return f


def loaded_plant(cfg, body, clock: Callable[[], float]):
    """``body`` under ``cfg.plant.tip_load`` (itself without one); its compliance from the
    samples the body was built from (``body.samples``). A body that solves its own loads
    (``apply_tip_load``: the contact plant, :mod:`softnav.plant.contact_plant`) is handed
    the load and returned."""
    load = cfg.plant.tip_load
    if hasattr(body, "apply_tip_load"):
        if load is not None:
            body.apply_tip_load(tip_force_n(cfg), load.start_s, clock)
        return body
    if load is None:
        return body
    return LoadedPlant(body, getattr(body, "samples", {}), tip_force_n(cfg), load.start_s, clock)
