"""Build the reduced model of a config from its sweep (``softnav rom``).

1. Snapshots: the sweep's solved displacement fields (its (a, b, 0) grid), plus full FEM
   solves at the interior points (a, b, c > 0) of a coarse grid (``rom.interior_levels``
   per axis, one solve per orbit of the chamber rotation), which the (a, b, 0) grid and its
   rotations do not contain; each from the nearest snapshot, as the sweep's continuation.
2. POD of the snapshots and of their exact rotated copies (:mod:`softnav.rom.basis`),
   ``rom.basis_size`` modes.
3. ECSW (:mod:`softnav.rom.ecsw`) of the solid cells, the fibre trusses and each chamber's
   pressure faces, trained on ``rom.training_states`` snapshots (rotated copies included)
   projected on the basis, to the relative tolerance ``rom.ecsw_tolerance``.
4. Validation: the reduced model against full FEM solves at ``rom.validation_points``
   random pressures in [0, u_max]^N (seeded; not used in training), and at the interior
   training points.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.hashing import file_hash, sections_hash
from softnav.rom.model import RomSample

log = logging.getLogger(__name__)

#: the config sections a reduced model depends on (its ``config_sha256``)
ROM_SECTIONS = ("robot", "solver", "sweep", "rom")


def rom_hash(cfg: Config) -> str:
    """The ``config_sha256`` of a rom.h5 of ``cfg``."""
    return sections_hash(cfg, ROM_SECTIONS)


def interior_points(u_max: float, levels: int, n_chambers: int, orbits: bool = True) -> np.ndarray:
    """(m, N) kPa: one representative per rotation orbit of the grid u_max * {1..levels}/levels
    in every chamber (all chambers pressurised); ``orbits`` False (a model without rotation
    copies): every point of that grid."""
    if levels <= 0:
        return np.zeros((0, n_chambers))
    lv = u_max * np.arange(1, levels + 1) / levels
    idx = np.stack(np.meshgrid(*[np.arange(levels)] * n_chambers, indexing="ij"), -1).reshape(-1, n_chambers)
    if not orbits:
        return np.array([lv[list(i)] for i in idx], float)
    reps = {min(tuple(np.roll(i, k)) for k in range(n_chambers)) for i in map(tuple, idx)}
    return np.array([lv[list(r)] for r in sorted(reps)], float)


@dataclass
class FemState:
    """Full FEM solutions: pressures (m, N) kPa, fields (m, n, 3) mm, tip positions (m, 3),
    tip axes (m, 3)."""

    pressure_kpa: np.ndarray
    u: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray


class SnapshotSet:
    """The snapshots with their rotated copies (for nearest-state starts and training)."""

    def __init__(self, P: np.ndarray, U: np.ndarray, maps):
        from softnav.rom.basis import rotate_field

        self.P0, self.U0, self.maps = P, U, maps
        N = P.shape[1]
        ks = range(N) if maps is not None else range(1)
        self.P = np.concatenate([np.roll(P, k, axis=1) for k in ks])
        self.src = np.concatenate([np.column_stack([np.arange(len(P)), np.full(len(P), k)]) for k in ks])
        self._rot = rotate_field
        self.N = N

    def field(self, i: int) -> np.ndarray:
        m, k = self.src[i]
        u = np.asarray(self.U0[m], float)
        return u if k == 0 else self._rot(u, self.maps[k], int(k), self.N)

    def nearest(self, p: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(self.P - p, axis=1)))


def fem_solve_near(model, snaps: SnapshotSet, p: np.ndarray):
    """Full FEM solve at p (N,) kPa from the nearest snapshot (continuation start)."""
    from softnav.fem.solve import Newton

    i = snaps.nearest(p)
    model.set_displacement(snaps.field(i))
    newton = Newton(model)
    newton.p_kpa, newton.gscale = snaps.P[i].copy(), 1.0
    res = newton.solve(p, increments=4)
    return res


def _fem_states(model, snaps, P, progress, label) -> FemState:
    us, tips, axes = [], [], []
    for p in P:
        res = fem_solve_near(model, snaps, p)
        if not res.converged:
            at = np.round(p, 3).tolist()
            raise InputError(f"rom: the full FEM solve at {at} kPa did not converge ({res.message})")
        us.append(model.u.copy())
        tips.append(res.pose.position_mm)
        axes.append(res.pose.axis)
        progress(label)
    n = model.u.shape[0]
    return FemState(
        np.asarray(P, float).reshape(-1, snaps.N),
        np.asarray(us).reshape(-1, n, 3),
        np.asarray(tips).reshape(-1, 3),
        np.asarray(axes).reshape(-1, 3),
    )


def _training_matrix(family, Q: np.ndarray, solves: list, scale: float = 1.0):
    """(G, b) of one family: for each state q_s the n rows K_s^-1 Phi_e^T f_e(q_s) per
    element, times ``scale`` / max(|q_s|, 1 mm).

    Why K_s^-1 (the unreduced reduced tangent at the state, ``solves[s]`` its LU): what a
    force error does is the displacement error K^-1 df it causes. The robot's internal
    forces are dominated by stiff components (near-incompressible cells, Kevlar fibres
    ~1e6 times stiffer than the rubber) that cancel to the small loads, so a force error
    of 1e-3 of |f| measured plainly is many millimetres at the tip (measured on the ci
    robot: ECSW to 1e-2 of the plain force gave 7 mm at the tip); measured through K^-1 the
    tolerance is a relative displacement error (the ``scale`` of a pressure family is the
    pressure u_max, its loads' factor)."""
    import scipy.linalg as sl

    rows = []
    for q, lu in zip(Q, solves):
        C = family.contributions(q)  # (E, n)
        rows.append(sl.lu_solve(lu, C.T) * (scale / max(float(np.linalg.norm(q)), 1.0)))
    if not rows:
        return np.zeros((0, family.E)), np.zeros(0)
    G = np.concatenate(rows)
    return G, G.sum(1)


@dataclass
class RomBuild:
    """What :func:`build_rom` gives (and rom.h5 holds): see :class:`softnav.io.schema.RomData`."""

    basis: np.ndarray
    singular_values: np.ndarray
    sample: RomSample
    errors: dict
    validation_pressure_kpa: np.ndarray
    validation_tip_error_mm: np.ndarray
    validation_axis_error_deg: np.ndarray
    interior_pressure_kpa: np.ndarray
    timing: dict = field(default_factory=dict)
    rotation_copies: bool = True
    kind: str = "global"
    #: the local model's lattice (rom.h5's LOCAL_ROM_FIELDS), else empty
    lattice: dict = field(default_factory=dict)


def rotation_copies(cfg: Config, points: np.ndarray):
    """The node maps of the rotation copies (:func:`softnav.rom.basis.rotation_maps`), or
    None: no copies when the config's sweep makes none (``sweep.symmetry_copies: false``:
    unequal chamber gains, the fabricated plant's truth config with its tilted gravity and
    per-chamber deviations) or when the mesh is not N-fold symmetric."""
    from softnav.rom.basis import rotation_maps

    if not cfg.sweep.symmetry_copies:
        return None
    return rotation_maps(points, cfg.robot.geometry.n_chambers)


def sweep_hashes(cfg: Config) -> set[str]:
    """The ``config_sha256`` a sweep of ``cfg`` may carry: the one sweep's, and without
    symmetry copies (3+ chambers) the merged sector sweeps' (softnav.sweep.sectors; the
    fabricated plant's truth sweep)."""
    from softnav.hashing import content_hash
    from softnav.sweep.engine import sweep_hash

    out = {sweep_hash(cfg)}
    if not cfg.sweep.symmetry_copies and cfg.robot.geometry.n_chambers > 2:
        from softnav.plant.deviations import sector_configs

        out.add(content_hash([sweep_hash(c) for c in sector_configs(cfg)]))
    return out


def read_snapshots(sweep_path: Path, cfg: Config):
    """(P (m, N) kPa, U (m, n, 3) mm) of the sweep's solved, converged samples; refuses a
    sweep of another config or without displacements."""
    from softnav.io import schema

    data = schema.read_sweep(sweep_path, displacements=True)
    if str(data.attrs.get("config_sha256")) not in sweep_hashes(cfg):
        raise InputError(
            f"{sweep_path}: made from another config (its config_sha256 differs from the robot, solver and "
            f"sweep sections of {cfg.name!r}); run `softnav sweep` with this config"
        )
    if data.displacement_mm is None:
        raise InputError(
            f"{sweep_path}: the sweep holds no displacement snapshots; set sweep.store_displacements: true "
            "in the config and run `softnav sweep` again"
        )
    s = data.samples
    rows = schema.grid_rows(s)  # the rows with displacements: solved, or their mirror images
    ok = np.asarray(s["converged"], bool)[rows]
    P = np.asarray(s["pressure_kpa"], float)[rows][ok]
    U = np.asarray(data.displacement_mm)[ok]
    return P, U


def _snapshots_and_model(cfg: Config, sweep_path: Path):
    """(P, U, full Model, rotation maps or None, SnapshotSet) of a rom build: the sweep's
    snapshots (refused if of another config or without displacements) and the model."""
    from softnav.fem.model import Model
    from softnav.mesh.build import build_mesh

    P, U = read_snapshots(Path(sweep_path), cfg)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    if U.shape[1:] != model.u.shape:
        raise InputError(f"{sweep_path}: displacements of shape {U.shape[1:]}, the mesh has {model.u.shape}")
    maps = rotation_copies(cfg, model.mesh.points)
    if maps is None:
        log.info("rom %s: no rotation copies (sweep.symmetry_copies false or an asymmetric mesh)", cfg.name)
    return P, U, model, maps, SnapshotSet(P, U, maps)


def build_rom(cfg: Config, sweep_path: Path, progress=None, workers: int = 1) -> RomBuild:
    """The reduced model of ``cfg`` from the snapshots of ``sweep_path`` (see module doc)."""
    from softnav.rom.basis import pod
    from softnav.rom.ecsw import nnls_sparse
    from softnav.rom.sampled import FaceFamily, SolidFamily, TrussFamily

    rc = cfg.rom
    progress = progress or (lambda label: None)
    if rc.kind == "local":
        return build_local_rom(cfg, sweep_path, progress, workers)
    t0 = time.perf_counter()
    P, U, model, maps, snaps = _snapshots_and_model(cfg, sweep_path)
    N = model.mesh.n_chambers
    timing = {"read_s": time.perf_counter() - t0}

    # 1. interior training solves and held-out validation solves (full FEM)
    t = time.perf_counter()
    P_int = interior_points(cfg.robot.u_max_kpa, rc.interior_levels, N, orbits=maps is not None)
    interior = _fem_states(model, snaps, P_int, progress, "interior")
    rng = np.random.default_rng(rc.seed)
    P_val = rng.uniform(0.0, cfg.robot.u_max_kpa, size=(rc.validation_points, N))
    validation = _fem_states(model, snaps, P_val, progress, "validation")
    timing["fem_s"] = time.perf_counter() - t

    # 2. POD of all snapshots and their rotations
    t = time.perf_counter()
    allP = np.concatenate([P, interior.pressure_kpa])
    allU = np.concatenate([np.asarray(U, float), interior.u])
    basis, sv = pod(allU, maps, rc.basis_size)
    basis[model._fixed] = 0.0
    snaps_all = SnapshotSet(allP, allU, maps)
    S = np.stack([snaps_all.field(i).ravel() for i in range(len(snaps_all.P))])  # (m_rot, ndof)
    proj = S - (S @ basis) @ basis.T
    pod_err = float(np.max(np.linalg.norm(proj.reshape(len(S), -1, 3), axis=2)))
    timing["pod_s"] = time.perf_counter() - t
    progress("pod")

    # 3. ECSW of each family
    t = time.perf_counter()
    m = len(S)
    pick = np.unique(np.linspace(0, m - 1, min(rc.training_states, m)).round().astype(int))
    Q = S[pick] @ basis
    solves = _tangents(model, basis, Q, snaps_all.P[pick])
    full = RomSample.full(model)
    ones = np.ones
    fams = {
        "solid": SolidFamily(model, full.hexes, basis, ones(len(full.hexes))),
        "truss": TrussFamily(model, full.trusses, basis, ones(len(full.trusses))),
    }
    for k in range(N):
        fams[f"faces_{k}"] = FaceFamily(model, k, full.faces[k], basis, ones(len(full.faces[k])))
    weights, errors = {}, {"pod_max_node_error_mm": pod_err}
    for name, fam in fams.items():
        scale = cfg.robot.u_max_kpa * 1e-3 if name.startswith("faces") else 1.0
        G, b = _training_matrix(fam, Q, solves, scale)
        w, rel = nnls_sparse(G, b, rc.ecsw_tolerance)
        weights[name] = w
        errors[f"ecsw_{name}_relative_residual"] = rel
        progress(f"ecsw {name}")
    timing["ecsw_s"] = time.perf_counter() - t

    def nz(w):
        i = np.flatnonzero(w > 0)
        return i, w[i]

    hx, hw = nz(weights["solid"])
    tx, tw = nz(weights["truss"])
    faces = [nz(weights[f"faces_{k}"]) for k in range(N)]
    sample = RomSample(hx, hw, tx, tw, [f[0] for f in faces], [f[1] for f in faces])

    # 4. validation of the reduced model against the full FEM
    t = time.perf_counter()
    from softnav.rom.model import ReducedModel

    rom = ReducedModel(model, basis, sample)
    val_pos, val_ax = _rom_errors(rom, cfg, validation)
    int_pos, int_ax = _rom_errors(rom, cfg, interior)
    timing["validation_s"] = time.perf_counter() - t
    errors.update(
        validation_tip_error_max_mm=float(val_pos.max(initial=0.0)),
        validation_axis_error_max_deg=float(val_ax.max(initial=0.0)),
        interior_tip_error_max_mm=float(int_pos.max(initial=0.0)),
        interior_axis_error_max_deg=float(int_ax.max(initial=0.0)),
    )
    timing["total_s"] = time.perf_counter() - t0
    return RomBuild(basis, sv, sample, errors, P_val, val_pos, val_ax, P_int, timing, maps is not None)


def build_local_rom(cfg: Config, sweep_path: Path, progress, workers: int = 1) -> RomBuild:
    """The local model of ``cfg`` (``rom.kind: local``, :mod:`softnav.rom.local`): the
    lattice of full FEM states (on ``workers`` processes), then its validation against
    full FEM solves at ``rom.validation_points`` random pressures (seeded, held out)."""
    from softnav.rom.local import LocalRom, build_lattice, lattice_levels

    rc = cfg.rom
    t0 = time.perf_counter()
    _, _, model, maps, snaps = _snapshots_and_model(cfg, sweep_path)
    N = model.mesh.n_chambers
    timing = {"read_s": time.perf_counter() - t0}
    t = time.perf_counter()
    levels = lattice_levels(cfg.robot.u_max_kpa, rc.lattice_levels)
    lat = build_lattice(model, snaps, levels, maps, progress, cfg=cfg, workers=workers)
    timing["lattice_s"] = time.perf_counter() - t
    t = time.perf_counter()
    rng = np.random.default_rng(rc.seed)
    P_val = rng.uniform(0.0, cfg.robot.u_max_kpa, size=(rc.validation_points, N))
    validation = _fem_states(model, snaps, P_val, progress, "validation")
    timing["fem_s"] = time.perf_counter() - t
    boxes, box_arrays = (
        None,
        {"box_index": np.zeros((0, N)), "box_offsets": np.zeros(1), "box_cells": [], "box_weights": []},
    )
    if rc.local_ecsw_tolerance is not None:
        from softnav.rom.box_ecsw import train_boxes
        from softnav.rom.local import expand_boxes

        t = time.perf_counter()
        box_arrays = train_boxes(cfg, model, lat, rc.local_ecsw_tolerance, progress, workers)
        boxes = expand_boxes(
            box_arrays["box_index"], box_arrays["box_offsets"], box_arrays["box_cells"], box_arrays["box_weights"],
            model, maps,
        )  # fmt: skip
        timing["ecsw_s"] = time.perf_counter() - t
    t = time.perf_counter()
    val_pos, val_ax = _rom_errors(LocalRom(model, lat, boxes), cfg, validation)
    timing["validation_s"] = time.perf_counter() - t
    n_cells = np.diff(np.asarray(box_arrays["box_offsets"], int))
    if n_cells.size == 0:  # every cell
        n_cells = np.array([len(model.conn)])
    errors = {
        "lattice_nodes_solved": len(lat.index),
        "box_cells_min": int(n_cells.min()),
        "box_cells_max": int(n_cells.max()),
        "validation_tip_error_max_mm": float(val_pos.max(initial=0.0)),
        "validation_axis_error_max_deg": float(val_ax.max(initial=0.0)),
    }
    timing["total_s"] = time.perf_counter() - t0
    arrays = {
        "lattice_levels_kpa": lat.levels_kpa,
        "lattice_index": lat.index,
        "lattice_u_mm": lat.u,
        "lattice_du_mm_per_kpa": lat.du,
        **box_arrays,
    }
    return RomBuild(
        np.zeros((model.ndof, 0)),
        np.zeros(0),
        RomSample.full(model),
        errors,
        P_val,
        val_pos,
        val_ax,
        np.zeros((0, N)),
        timing,
        maps is not None,
        kind="local",
        lattice=arrays,
    )


def _tangents(model, basis, Q, P) -> list:
    """LU factors of the unreduced reduced tangent (every element, weight 1) at each
    training state q_s with its pressures."""
    import scipy.linalg as sl

    from softnav.rom.model import ReducedModel

    full = ReducedModel(model, basis, RomSample.full(model))
    return [sl.lu_factor(full.residual(q, p)[1]) for q, p in zip(Q, P)]


def _rom_errors(rom, cfg, states: FemState):
    """Tip position (mm) and axis (deg) errors of the reduced model, solved from rest
    (the local model: from its cell's corner state)."""
    pos, ax = [], []
    for p, tip, axis in zip(states.pressure_kpa, states.tip_mm, states.axis):
        res = rom.newton(cfg.solver).solve(p)
        if not res.converged:
            pos.append(math.inf)
            ax.append(math.inf)
            continue
        assert res.pose is not None
        pos.append(float(np.linalg.norm(res.pose.position_mm - tip)))
        ax.append(math.degrees(math.acos(float(np.clip(res.pose.axis @ axis, -1.0, 1.0)))))
    return np.asarray(pos), np.asarray(ax)


def sweep_file_hash(path: Path) -> str:
    return file_hash(path)
