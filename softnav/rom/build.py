"""Build the reduced model of a config from its sweep (``softnav rom``): the local model of
:mod:`softnav.rom.local`.

1. Snapshots: the sweep's solved displacement fields (refused if of another config or
   without displacements), the continuation starts of the lattice's full FEM solves.
2. The lattice of full FEM states and their sensitivities (``rom.lattice_levels``, one
   solve per rotation orbit), on ``workers`` processes.
3. ECSW of the rubber cells per lattice box (:mod:`softnav.rom.box_ecsw`,
   ``rom.local_ecsw_tolerance``).
4. Validation: the reduced model against full FEM solves at ``rom.validation_points``
   random pressures in [0, u_max]^N (seeded; not used in training).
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
from softnav.hashing import sections_hash
from softnav.rom.model import RomSample
from softnav.rom.sampled import element_name

log = logging.getLogger(__name__)

#: the config sections a reduced model depends on (its ``config_sha256``)
ROM_SECTIONS = ("robot", "solver", "sweep", "rom")


def rom_hash(cfg: Config) -> str:
    """The ``config_sha256`` of a rom.h5 of ``cfg``."""
    return sections_hash(cfg, ROM_SECTIONS)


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
        """(n, 3) mm: displacement field of row i of ``self.P``, its source snapshot rotated by k chambers."""
        m, k = self.src[i]
        u = np.asarray(self.U0[m], float)
        return u if k == 0 else self._rot(u, self.maps[k], int(k), self.N)

    def nearest(self, p: np.ndarray) -> int:
        """Row of ``self.P`` nearest (Euclidean, kPa) to the pressures p (N,)."""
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
    #: the lattice (rom.h5's LOCAL_ROM_FIELDS)
    lattice: dict = field(default_factory=dict)
    #: the full model's solid element (rom.h5's ``element``, softnav.rom.sampled.element_name)
    element: str = ""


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
    """The local model of ``cfg`` (:mod:`softnav.rom.local`) from the snapshots of
    ``sweep_path``: the lattice of full FEM states (on ``workers`` processes), then its
    validation against full FEM solves at ``rom.validation_points`` random pressures
    (seeded, held out)."""
    from softnav.rom.local import LocalRom, build_lattice, lattice_levels

    rc = cfg.rom
    progress = progress or (lambda label: None)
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
        lattice=arrays,
        element=element_name(model),
    )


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
