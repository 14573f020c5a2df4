"""Stage ``solve``: one quasi-static FEM solve at a pressure vector (from rest)."""

from __future__ import annotations

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.fem.model import Model
from softnav.fem.solve import SolveResult, solve_from_rest
from softnav.mesh.build import build_mesh


def check_pressure(cfg: Config, pressure_kpa) -> np.ndarray:
    """Host-side safety: refuse a pressure vector of the wrong length or outside [0, u_max]."""
    p = np.asarray(pressure_kpa, float)
    n, umax = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    if p.shape != (n,):
        raise InputError(f"--pressure: expected {n} values (one per chamber), got {p.size}")
    bad = ~np.isfinite(p) | (p < 0) | (p > umax)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"--pressure: chamber {k + 1} = {p[k]} kPa outside [0, u_max_kpa = {umax}]")
    return p


def run(cfg: Config, pressure_kpa, with_sensitivity: bool = True):
    """Returns (SolveResult, Model) for ``pressure_kpa`` (N,) kPa."""
    p = check_pressure(cfg, pressure_kpa)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    res = solve_from_rest(model, p, with_sensitivity=with_sensitivity)
    return res, model


def result_json(cfg: Config, res: SolveResult) -> dict:
    out = {
        "pressure_kpa": res.pressure_kpa.tolist(),
        "u_max_kpa": cfg.robot.u_max_kpa,
        "converged": res.converged,
        "newton_iterations": res.newton_iterations,
        "increments": res.increments,
        "residual": res.residual,
        "seconds": res.seconds,
        "timing": res.timing,
        "message": res.message,
    }
    if res.converged:
        out.update(
            tip_position_mm=res.pose.position_mm.tolist(),
            tip_axis=res.pose.axis.tolist(),
            bending_angle_deg=res.pose.bending_deg,
            steering_angle_deg=res.pose.steering_deg,
        )
        if res.dpos_du is not None:
            out.update(dpos_du_mm_per_kpa=res.dpos_du.tolist(), daxis_du_per_kpa=res.daxis_du.tolist())
    return out
