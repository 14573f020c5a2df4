"""Probe data of a known deviated robot, for the tests and benchmarks of calibration.

The "truth" robot is the config's robot with known deviations (shear modulus and fibre
modulus factors, per-chamber gains), solved by the same FEM model at a Latin hypercube
design over [0, u_max]^N; its tip poses are mapped into a tracker frame by a known rigid
registration and coil offset, and seeded Gaussian noise is added to the measured
pressures, positions and axes. The injected values are written to the file attribute
``truth`` (JSON, keyed by the names of ``calibration.json``'s parameters), so that
``softnav calibrate`` can report them beside its estimates.

This is the test the issue asks for ("calibration recovers known deviations on the ci
robot"); the simulated robot of ``softnav probe`` (softnav.plant) is the harder one, with
deviations the model cannot represent.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from softnav.calibrate import rigid
from softnav.calibrate.params import DEG
from softnav.config import Config

__all__ = ["Truth", "design", "synthesize", "truth_config"]


@dataclass(frozen=True)
class Truth:
    """Injected deviations (factors on the config's robot) and the measurement set-up."""

    shear_scale: float = 1.08
    fibre_scale: float = 0.8
    gains: tuple[float, ...] | None = (1.04, 0.97, 1.0 / (1.04 * 0.97))
    rotation_deg: tuple[float, float, float] = (1.5, -2.0, 2.5)
    translation_mm: tuple[float, float, float] = (3.0, -2.0, 1.5)
    coil_offset_mm: float = 2.0
    position_noise_mm: float = 0.05
    axis_noise_deg: float = 0.05
    pressure_noise_kpa: float = 0.02
    #: a law the model does not have: the truth is Yeoh with C10 = shear_scale mu / 2 and
    #: C20 = yeoh_c20_ratio C10 (None: the model's own law, scaled)
    yeoh_c20_ratio: float | None = None


def truth_config(cfg: Config, truth: Truth) -> Config:
    """``cfg`` with its robot deviated as ``truth`` says (chamber gains set, symmetry off)."""
    r = cfg.robot
    material = r.material.with_shear_scale(truth.shear_scale)
    if truth.yeoh_c20_ratio is not None:
        from softnav.config import Material

        c10 = 0.5 * truth.shear_scale * r.material.initial_shear_modulus_mpa
        material = Material(
            law="yeoh",
            c10_mpa=c10,
            c20_mpa=truth.yeoh_c20_ratio * c10,
            bulk_modulus_mpa=r.material.bulk_modulus_mpa,
            density_kg_m3=r.material.density_kg_m3,
        )
    robot = r.model_copy(
        update={
            "material": material,
            "wrapping": r.wrapping.model_copy(
                update={"fibre_modulus_mpa": r.wrapping.fibre_modulus_mpa * truth.fibre_scale}
            ),
            "chamber_gains": truth.gains,
        }
    )
    return cfg.model_copy(update={"robot": robot})


def design(n_chambers: int, u_max_kpa: float, m: int, seed: int) -> np.ndarray:
    """(m, N) pressures: a Latin hypercube over [0, u_max]^N (scipy.stats.qmc, seeded)."""
    from scipy.stats import qmc

    return u_max_kpa * qmc.LatinHypercube(n_chambers, seed=seed).random(m)


def true_values(cfg: Config, truth: Truth) -> dict:
    """The truth keyed by the parameter names of calibration.json."""
    t = truth_config(cfg, truth)
    m = t.robot.material
    out: dict = {"fibre_modulus_mpa": t.robot.wrapping.fibre_modulus_mpa}
    if m.law == "neo_hooke" or cfg.robot.material.law == "neo_hooke":
        out["shear_modulus_mpa"] = m.initial_shear_modulus_mpa
    if m.law != "neo_hooke":
        keys = ("c10_mpa", "c01_mpa", "c20_mpa", "c30_mpa")
        out.update({k: getattr(m, k) for k in keys if getattr(m, k) is not None})
        out["initial_shear_modulus_mpa"] = m.initial_shear_modulus_mpa
    out["bulk_modulus_mpa"] = m.bulk_modulus_mpa
    for k, g in enumerate(truth.gains or (1.0,) * cfg.robot.geometry.n_chambers):
        out[f"gain_{k + 1}"] = g
        out[f"offset_{k + 1}_kpa"] = 0.0  # the synthetic sensor has no zero error
    for i, ax in enumerate("xyz"):
        out[f"rotation_{ax}_deg"] = truth.rotation_deg[i]
        out[f"translation_{ax}_mm"] = truth.translation_mm[i]
    out["coil_offset_mm"] = truth.coil_offset_mm
    return out


def solve_truth(cfg: Config, truth: Truth, pressure_kpa: np.ndarray):
    """Robot-frame tip centres and axes (M, 3) of the truth robot, by continuation from
    point to point (each solve starts at the previous equilibrium)."""
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, tip_pose
    from softnav.mesh.build import build_mesh

    t = truth_config(cfg, truth)
    model = Model.build(build_mesh(t.robot), t.robot, t.solver)
    newton = Newton(model)
    c, a = np.zeros((len(pressure_kpa), 3)), np.zeros((len(pressure_kpa), 3))
    for i, p in enumerate(pressure_kpa):
        res = newton.solve(p)
        if not res.converged:
            model.set_displacement(np.zeros_like(model.u))
            newton = Newton(model)
            res = newton.solve(p)
        if not res.converged:
            raise RuntimeError(f"truth robot did not converge at {p} kPa: {res.message}")
        pose = tip_pose(model)
        c[i], a[i] = pose.position_mm, pose.axis
    return c, a


def synthesize(cfg: Config, truth: Truth, m: int, seed: int = 0, pressure_kpa: np.ndarray | None = None):
    """A :class:`softnav.io.schema.ProbeData` of m design points of the truth robot."""
    from softnav.io.schema import ProbeData

    n, umax = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    p = design(n, umax, m, seed) if pressure_kpa is None else np.asarray(pressure_kpa, float)
    m = len(p)
    c, a = solve_truth(cfg, truth, p)
    rng = np.random.default_rng(seed + 1)
    R = rigid.rotation(np.asarray(truth.rotation_deg) * DEG)
    pos = (c + truth.coil_offset_mm * a) @ R.T + np.asarray(truth.translation_mm)
    pos += rng.normal(0.0, truth.position_noise_mm / np.sqrt(3.0), pos.shape)
    ax = a @ R.T + rng.normal(0.0, truth.axis_noise_deg * DEG / np.sqrt(2.0), a.shape)
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    pm = p + rng.normal(0.0, truth.pressure_noise_kpa, p.shape)
    points = {
        "index": np.arange(m, dtype=np.int32),
        "phase": np.array(["design"] * m, dtype=object),
        "time_s": np.arange(m, dtype=float),
        "settle_s": np.zeros(m),
        "settled": np.ones(m, dtype=np.int8),
        "command_kpa": p,
        "pressure_kpa": pm,
        "tip_position_mm": pos,
        "tip_axis": ax,
        "position_std_mm": np.full(m, truth.position_noise_mm),
        "true_pressure_kpa": p,
        "true_tip_position_mm": c,
        "true_tip_axis": a,
    }
    stream = {
        "time_s": np.zeros(0),
        "point": np.zeros(0, dtype=np.int32),
        "command_kpa": np.zeros((0, n)),
        "pressure_kpa": np.zeros((0, n)),
        "tip_position_mm": np.zeros((0, 3)),
        "tip_axis": np.zeros((0, 3)),
    }
    attrs = {
        "config_sha256": "synthetic",
        "link": "synthetic",
        "status": "complete",
        "message": json.dumps(asdict(truth)),
        "design": "latin_hypercube",
        "seed": seed,
        "simulated": 1,
        "u_max_kpa": umax,
        "n_chambers": n,
        "truth": json.dumps(true_values(cfg, truth)),
    }
    return ProbeData(points=points, stream=stream, attrs=attrs)
