"""ECSW of the solid cells per lattice box of the local model (``rom.local_ecsw_tolerance``).

The rubber cells cost ~90 % of an evaluation of the local model (measured on the paper
robot with the 8-node element: 44.5 of 50 ms with the tangent; the trusses 0.5 ms, each
chamber's faces 0.6 ms; on the ci robot with the 20-node element, one BLAS thread, CPU
time at n = 31: the 552 cells 73 ms, the 768 fibre points 4.9 ms, a chamber's faces 0.7 ms,
their polynomial 0.03 ms), so only the cells are sampled: the wrap's fibre points and the
pressure faces stay complete and exact.

Training (per box; Farhat, Avery, Chapman & Cortial 2014, with the rows in the energy
norm): the states are the box's 2^N corner states, N tangent states per corner
(u_k + dU_k dp, half a level towards the box) and ``RANDOM_STATES`` states u_k + dU_k (p - p_k)
at random p in the box (k the nearest corner) plus a random perturbation of
``PERTURBATION_MM`` per mode, so that forces off the solution manifold (the Newton
iterates') are trained too. Each state's rows are K_s^-1/2 Phi^T f_e(q_s) of every cell
e, normalised by the norm of their sum, with K_s the unreduced reduced tangent at the
state itself. (Measured: K_s of the nearest corner instead, 3x cheaper to train, keeps
94-236 cells per box and gives 0.367 mm / 0.242 deg at bench_rom's 20 points: the target
missed.)
Why K^-1/2, measured (prototypes on the paper robot, 20 held-out points): plain rows keep
120-460 cells and the Newton does not converge at some points; K^-1 rows (the global
model's) keep 2-16 cells and do not converge; K^-1/2 measures the force error in the
energy norm, between the two, and at 1e-3 keeps 224-301 cells with a tip error of
max 0.318 mm, median 0.053 mm.
"""

from __future__ import annotations

import itertools

import numpy as np

from softnav.config import Config
from softnav.fem.model import Model
from softnav.mesh.build import build_mesh
from softnav.rom.basis import rotation_maps
from softnav.rom.ecsw import nnls_sparse
from softnav.rom.local import Lattice, LocalRom, _pid
from softnav.sweep.executors import thread_limits

#: random training states per box, and their perturbation per mode (mm)
RANDOM_STATES = 16
PERTURBATION_MM = 0.5


def box_orbits(L: int, N: int, rotations: bool) -> list[tuple[int, ...]]:
    """The boxes (lower corners in 0..L-2) to train: one per rotation orbit."""
    idx = list(itertools.product(range(L - 1), repeat=N))
    if rotations:
        idx = sorted({min(tuple(np.roll(i, k).tolist()) for k in range(N)) for i in idx})
    return idx


def train_box(rom, lo, tol: float, seed: int = 0):
    """(cell ids, weights) of box ``lo`` of a :class:`softnav.rom.local.LocalRom` built
    with every element (module doc)."""
    rng = np.random.default_rng([seed, *lo])
    rm, u0, B = rom.cell_model(lo)
    N, n = rom.n_chambers, B.shape[1]
    corners = [tuple(a + b for a, b in zip(lo, d)) for d in itertools.product((0, 1), repeat=N)]
    states = []  # (u, p)
    for k in corners:
        u, du, p = rom.corner_state(k)
        states.append((u, p))
        for j in range(N):
            dp = np.zeros(N)
            dp[j] = 0.5 * (rom.levels[lo[j] + 1] - rom.levels[lo[j]]) * (1 if k[j] == lo[j] else -1)
            states.append((u + du @ dp, p + dp))
    plo, phi = rom.levels[list(lo)], rom.levels[[i + 1 for i in lo]]
    for _ in range(RANDOM_STATES):
        ps = rng.uniform(plo, phi)
        k = min(corners, key=lambda c: float(np.linalg.norm(rom.levels[list(c)] - ps)))
        u, du, p = rom.corner_state(k)
        states.append((u + du @ (ps - p) + B @ (PERTURBATION_MM * rng.normal(size=n)), ps))
    fam = rm.solid
    rows = []
    for u, p in states:
        q = B.T @ (u - u0)
        C = fam.contributions(q)  # (E, n)
        Ks = rm.residual(q, p)[1]
        ev, V = np.linalg.eigh(0.5 * (Ks + Ks.T))
        blk = ((V / np.sqrt(np.abs(ev))) @ V.T) @ C.T  # (n, E)
        nb = float(np.linalg.norm(blk.sum(1)))
        if nb > 0:
            rows.append(blk / nb)
    G = np.concatenate(rows)
    w, _ = nnls_sparse(G, G.sum(1), tol)
    ids = np.flatnonzero(w > 0)
    return ids, w[ids]


_WORKER: dict = {}


def _init_worker(cfg_json: str, lattice_arrays: tuple, rotations: bool) -> None:  # pragma: no cover - a worker

    cfg = Config.model_validate_json(cfg_json)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    maps = rotation_maps(model.mesh.points, model.mesh.n_chambers) if rotations else None
    levels, index, u, du = lattice_arrays
    _WORKER["rom"] = LocalRom(model, Lattice(levels, index, u, du, maps), cache=1)


def _box_task(args):  # pragma: no cover - runs in a worker process
    lo, tol, seed = args
    return train_box(_WORKER["rom"], lo, tol, seed)


def train_boxes(cfg, model, lattice, tol: float, progress=None, workers: int = 1) -> dict:
    """rom.h5's box_* arrays: the ECSW sample of every box orbit representative (on
    ``workers`` spawned processes, one BLAS thread each; the same samples whatever the count)."""
    progress = progress or (lambda label: None)
    N = model.mesh.n_chambers
    reps = box_orbits(len(lattice.levels_kpa), N, lattice.maps is not None)
    tasks = [(lo, tol, int(cfg.rom.seed)) for lo in reps]
    results = []
    if workers > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        arrays = (lattice.levels_kpa, lattice.index, lattice.u, lattice.du)
        with thread_limits(1):
            pool = cf.ProcessPoolExecutor(
                max_workers=workers,
                mp_context=mp.get_context("spawn"),
                initializer=_init_worker,
                initargs=(cfg.model_dump_json(), arrays, lattice.maps is not None),
            )
            # start the workers (and their initializer) while the thread limits hold: a pool
            # spawns lazily, and later its workers ran 2 BLAS threads each on 2 cores (4x slower)
            list(pool.map(_pid, range(workers)))
        try:
            for r in pool.map(_box_task, tasks):
                results.append(r)
                progress("ecsw")
        finally:
            pool.shutdown(cancel_futures=True)
    else:
        rom = LocalRom(model, lattice, cache=1)  # each box is trained once
        for t in tasks:
            results.append(train_box(rom, *t))
            progress("ecsw")
    sizes = [len(ids) for ids, _ in results]
    return {
        "box_index": np.asarray(reps, np.int64).reshape(-1, N),
        "box_offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "box_cells": np.concatenate([ids for ids, _ in results]).astype(np.int64),
        "box_weights": np.concatenate([w for _, w in results]),
    }
