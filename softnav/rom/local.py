"""Local affine reduced bases on a lattice of full FEM states (``softnav rom``).

Why local (measured, docs/rom.md): one global POD basis of the paper robot locks. Its
Galerkin solution is 12-27 mm off at random pressures although the basis represents
every snapshot to 0.03 mm, because the near-inextensible Kevlar rings and the nearly
incompressible cells punish any combination of modes that leaves the curved solution
manifold. Within a small box of pressure space that manifold is nearly flat, and a basis
that holds the exact tangent directions dU/dp there does not lock to first order:
K (dU/dp) = dF/dp, so the Galerkin error's load on the stiff directions is the pressure
loads' work on the approximation error, which is small.

The lattice: levels l_0 = 0 < ... < l_{L-1} = u_max per chamber (``rom.lattice_levels``,
fractions of u_max, graded towards 0 where the rings switch between slack and taut), and
at every node the full FEM state u and its displacement sensitivities dU/dp (one full
solve per rotation orbit, continued from the nearest solved state; the rotated copies are
exact, :mod:`softnav.rom.basis`).

A query p lies in one lattice box (cell). Its model: offset u0 the state of the box's
lower corner; basis the orthonormalised [every other corner's state minus u0, h dU/dp at
every corner] (h the mean level spacing; 31 vectors for three chambers), zero on the
clamp (the same affine space whichever corner is the offset); the physics the same
:class:`~softnav.rom.model.ReducedModel` (the rubber cells sampled per box by
:mod:`softnav.rom.box_ecsw`, the fibre points complete, the faces as their exact polynomial)
solved by the same reduced Newton.
Measured on the paper robot with the 8-node Q1/P0 cells and the wrap's hoop-ring trusses
(``benchmarks/bench_rom.py``, 20 random held-out pressures; not yet re-measured on the
20-node element, docs/rom.md "Element"):
tip error max 0.181 mm, axis max 0.136 deg with the default ECSW (0.171 mm / 0.124 deg
with every cell); with the uniform-ish levels 0, .1, .25, .4, ... (unreduced prototype)
0.31 mm, at a chamber at 1.1 kPa, the rings' band.

The state carried between solves (``RomResult.q`` of this model) is the reconstructed
displacement u (ndof,), so a query that crosses into another cell starts from the
previous state projected on the new cell's space (state transfer), and after a reset
from the state of the box corner nearest p, an exact equilibrium of the full model with gravity
(no load path from rest is ever needed). At a box face the two boxes' (hyper-reduced)
Galerkin solutions differ by their errors: measured on the paper robot at 12 random face
points, the tip jumps by max 0.071 mm (median 0.028), the axis by max 0.051 deg.
"""

from __future__ import annotations

import itertools
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.fem.model import Model
from softnav.fem.solve import Newton
from softnav.mesh.build import build_mesh
from softnav.rom.basis import cell_maps, rotate_field
from softnav.rom.model import ReducedModel, ReducedNewton, RomResult, RomSample
from softnav.rom.sampled import FaceFamily, QuadraticFaces
from softnav.sweep.executors import thread_limits

#: cells whose models are kept built by a solver. A cell's model costs 46-111 ms to build
#: and ~9 MB with its ECSW sample (paper robot); the paper's figure-eight visits 26 boxes
#: (54 crossings), so 16 thrashed
CELL_CACHE = 64


def lattice_levels(u_max: float, fractions) -> np.ndarray:
    """(L,) kPa of the lattice's levels per chamber."""
    return float(u_max) * np.asarray(fractions, float)


def lattice_orbits(L: int, N: int, rotations: bool) -> list[tuple[int, ...]]:
    """The lattice nodes to solve: one per rotation orbit (the lexicographically smallest
    rotation), ordered by index sum so that each has a solved neighbour to start from."""
    idx = list(itertools.product(range(L), repeat=N))
    if rotations:
        idx = sorted({min(tuple(np.roll(i, k).tolist()) for k in range(N)) for i in idx})
    return sorted(idx, key=lambda i: (sum(i), i))


def rotate_node(ix, u: np.ndarray, du: np.ndarray, maps, k: int):
    """The lattice node ix rolled by k sectors with its state (ndof,) and sensitivities
    (ndof, N): chamber c's pressure becomes chamber c + k's."""
    N = len(ix)
    key = tuple(np.roll(np.asarray(ix), k).tolist())
    if k == 0:
        return key, u, du
    ur = rotate_field(u.reshape(-1, 3), maps[k], k, N).ravel()
    dur = np.zeros_like(du)
    for c in range(N):
        dur[:, (c + k) % N] = rotate_field(du[:, c].reshape(-1, 3), maps[k], k, N).ravel()
    return key, ur, dur


@dataclass
class Lattice:
    """The solved lattice nodes: levels (L,) kPa, index (m, N) int, u (m, ndof) mm,
    du (m, ndof, N) mm/kPa; ``maps`` the rotation node maps (None: every node solved)."""

    levels_kpa: np.ndarray
    index: np.ndarray
    u: np.ndarray
    du: np.ndarray
    maps: list | None

    def nodes(self) -> dict:
        """index tuple -> (u, du) of every lattice node (the rotated copies filled in)."""
        out: dict = {}
        N = self.index.shape[1]
        for ix, u, du in zip(self.index, self.u, self.du):
            ix = tuple(int(i) for i in ix)
            for k in range(N if self.maps is not None else 1):
                key, ur, dur = rotate_node(ix, u, du, self.maps, k)
                out.setdefault(key, (ur, dur))
        L = len(self.levels_kpa)
        if len(out) != L**N:
            raise ValueError(f"lattice: {len(out)} of {L**N} nodes (a rotation copy is missing)")
        return out


def _solve_node(model, p, start_u, start_p, pred, snap_u, snap_p):
    """u (ndof,), dU/dp (ndof, N) of the full FEM at p: from a solved neighbour with the
    tangent predictor in one increment (the sweep's continuation), else (or when that
    fails) from (start_u, start_p) in 4 increments; None if that fails too."""
    res = None
    if pred is not None:
        model.set_displacement(start_u + (pred @ (p - start_p)).reshape(-1, 3))
        nw = Newton(model)
        nw.p_kpa, nw.gscale = p.copy(), 1.0
        res = nw.solve(p, increments=1, with_sensitivity=True)
    if res is None or not res.converged:
        model.set_displacement(snap_u if pred is None else start_u)
        nw = Newton(model)
        nw.p_kpa, nw.gscale = np.asarray(snap_p if pred is None else start_p, float).copy(), 1.0
        res = nw.solve(p, increments=4, with_sensitivity=True)
    if not res.converged:
        return None
    return model.u.ravel().copy(), nw.dU_dp.copy()


_WORKER: dict = {}


def _pid(_) -> int:  # pragma: no cover - runs in a worker process
    import os

    return os.getpid()


def _node_task(args):  # pragma: no cover - runs in a worker process
    cfg_json, rest = args[0], args[1:]
    if _WORKER.get("cfg") != cfg_json:
        cfg = Config.model_validate_json(cfg_json)
        _WORKER.update(cfg=cfg_json, model=Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver))
    return _solve_node(_WORKER["model"], *rest)


def build_lattice(model, snaps, levels_kpa: np.ndarray, maps, progress=None, cfg=None, workers: int = 1) -> Lattice:
    """Full FEM states and sensitivities at the lattice nodes (one per orbit with ``maps``).

    In waves of equal index sum: every node of a wave starts from the nearest state solved
    in the waves before (or the nearest sweep snapshot, if nearer), so the nodes of a wave
    are independent and run on ``workers`` processes (``cfg`` given; one BLAS thread each),
    and the lattice is the same whatever the worker count."""
    progress = progress or (lambda label: None)
    N = model.mesh.n_chambers
    todo = lattice_orbits(len(levels_kpa), N, maps is not None)
    solved_p: list = []
    solved: list = []  # (u, du) of solved_p rows (rotated copies included)
    found: dict = {}
    pool = None
    if workers > 1 and cfg is not None:
        import concurrent.futures as cf
        import multiprocessing as mp

        with thread_limits(1):
            pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
            # start the interpreters now, while the environment holds the thread limits (a
            # pool spawns lazily: started later, its workers ran 2 BLAS threads each on 2 cores)
            list(pool.map(_pid, range(workers)))
    cfg_json = cfg.model_dump_json() if cfg is not None else ""
    try:
        for wave in sorted({sum(ix) for ix in todo}):
            nodes = [ix for ix in todo if sum(ix) == wave]
            tasks = []
            for ix in nodes:
                p = levels_kpa[list(ix)]
                i = snaps.nearest(p)
                snap_u, snap_p = snaps.field(i), snaps.P[i]
                start_u, start_p, pred = snap_u, snap_p, None
                if solved_p:
                    dist = np.linalg.norm(np.asarray(solved_p) - p, axis=1)
                    j = int(np.argmin(dist))
                    if dist[j] < float(np.linalg.norm(snap_p - p)):
                        start_u, start_p, pred = solved[j][0].reshape(-1, 3), solved_p[j], solved[j][1]
                tasks.append((p, start_u, start_p, pred, snap_u, snap_p))
            if pool is not None:
                results = list(pool.map(_node_task, [(cfg_json, *t) for t in tasks]))
            else:
                results = [_solve_node(model, *t) for t in tasks]
            for ix, t, r in zip(nodes, tasks, results):
                if r is None:
                    at = np.round(t[0], 3).tolist()
                    raise InputError(f"rom: the full FEM solve at lattice node {at} kPa did not converge")
                found[ix] = r
                for k in range(N if maps is not None else 1):
                    key, ur, dur = rotate_node(ix, r[0], r[1], maps, k)
                    solved_p.append(levels_kpa[list(key)])
                    solved.append((ur, dur))
                progress("lattice")
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    index = list(found)
    return Lattice(
        np.asarray(levels_kpa, float),
        np.asarray(index, np.int64),
        np.asarray([found[i][0] for i in index]),
        np.asarray([found[i][1] for i in index]),
        maps,
    )


def expand_boxes(index, offsets, cells, weights, model, maps) -> dict | None:
    """lower corner -> (cell ids, weights) of every box from the stored orbit
    representatives (rom.h5's box_*), the rotated boxes' samples the rotated cells; None
    when no box has a sample (every cell)."""
    if len(index) == 0:
        return None
    cmaps = cell_maps(model.conn, maps) if maps is not None else [np.arange(len(model.conn))]
    out: dict = {}
    for i, lo in enumerate(np.asarray(index)):
        ids = np.asarray(cells[offsets[i] : offsets[i + 1]], np.int64)
        w = np.asarray(weights[offsets[i] : offsets[i + 1]], float)
        for k in range(len(cmaps)):
            key = tuple(np.roll(lo, k).tolist())
            out.setdefault(key, (cmaps[k][ids], w))
    return out


class LocalRom:
    """The local reduced model of a full :class:`softnav.fem.model.Model` on a :class:`Lattice`.

    Same interface as :class:`softnav.rom.model.ReducedModel` where the rest of softnav
    uses one (``n_chambers``, ``n``, ``displacement(q)``, ``newton(solver)``), with the
    state q the full displacement (ndof,)."""

    def __init__(self, model, lattice: Lattice, boxes: dict | None = None, cache: int = CELL_CACHE):
        self.model = model
        #: box models kept built (the ECSW training builds each box once: it keeps 1; an
        #: unsampled box model is ~4x the size of a sampled one)
        self.cache = int(cache)
        self.lattice = lattice
        #: lower corner -> (cell ids, weights): the ECSW sample of each box's solid cells
        #: (softnav.rom.box_ecsw); None: every cell
        self.boxes = boxes
        self.levels = np.asarray(lattice.levels_kpa, float)
        self._nodes = lattice.nodes()
        self.n_chambers = model.mesh.n_chambers
        self.n = model.ndof
        self.size_mm = model.size_mm
        self.h = float(np.mean(np.diff(self.levels)))
        self._mid = 0.5 * (self.levels[1:] + self.levels[:-1])
        self._cells: OrderedDict = OrderedDict()
        self.sample = RomSample.full(model)

    def cell(self, p: np.ndarray) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(lower corner, nearest corner) lattice indices of the box holding p (N,) kPa
        (clamped to the lattice)."""
        L = len(self.levels)
        lo = tuple(min(max(int(np.searchsorted(self.levels, x)) - 1, 0), L - 2) for x in p)
        near = tuple(int(np.searchsorted(self._mid, x)) for x in p)
        c = tuple(min(max(ci, li), li + 1) for ci, li in zip(near, lo))
        return lo, c

    def cell_model(self, lo):
        """(ReducedModel, offset u0 (ndof,), basis B (ndof, n)) of the box with lower corner
        lo (cached). The affine space u_c + span{u_j - u_c, dU_j} of the corners j is the same
        whichever corner c is the offset, so one model serves the whole box; its offset is
        the lower corner."""
        if lo in self._cells:
            self._cells.move_to_end(lo)
            return self._cells[lo]
        N = self.n_chambers
        u0, _ = self._nodes[lo]
        D = []
        for d in itertools.product((0, 1), repeat=N):
            nb = tuple(a + b for a, b in zip(lo, d))
            u, du = self._nodes[nb]
            if nb != lo:
                D.append(u - u0)
            D += [du[:, k] * self.h for k in range(N)]
        A = np.array(D).T
        A[self.model._fixed] = 0.0
        Uq, s, _ = np.linalg.svd(A, full_matrices=False)
        B = np.ascontiguousarray(Uq[:, s > 1e-8 * s[0]])
        sample = self.sample
        if self.boxes is not None:
            ids, w = self.boxes[lo]
            full = self.sample
            sample = RomSample(ids, w, full.fibres, full.fibre_w, full.faces, full.face_w)
        rm = ReducedModel(self.model, B, sample, offset=u0)
        rm.faces = [QuadraticFaces(f) if isinstance(f, FaceFamily) else f for f in rm.faces]
        out = (rm, u0, B)
        self._cells[lo] = out
        if len(self._cells) > self.cache:
            self._cells.popitem(last=False)
        return out

    def corner_state(self, c):
        """(u (ndof,), du (ndof, N), p (N,) kPa) of lattice node c."""
        u, du = self._nodes[c]
        return u, du, self.levels[list(c)]

    def displacement(self, q: np.ndarray) -> np.ndarray:
        """(n_nodes, 3): the state q is the displacement itself."""
        return np.asarray(q, float).reshape(-1, 3)

    def newton(self, solver) -> "LocalNewton":
        """The warm-started solver of this model (:class:`LocalNewton`)."""
        return LocalNewton(self, solver)


class LocalNewton:
    """Warm-started solves of a :class:`LocalRom`: the cell of the target pressure, its
    reduced Newton (:class:`softnav.rom.model.ReducedNewton`, tangent predictor) from the
    current state projected on the cell's space; from the cell's corner state when there
    is none (after :meth:`reset`) or the transferred start fails."""

    def __init__(self, rom: LocalRom, solver):
        self.rom, self.solver = rom, solver
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next solve starts from the corner state of its cell."""
        self.u: np.ndarray | None = None
        self.dU: np.ndarray | None = None
        self.p_kpa = np.zeros(self.rom.n_chambers)
        self._key: tuple | None = None
        self._inner: ReducedNewton | None = None

    def _start(self, lo, near, from_state: bool) -> ReducedNewton:
        rm, u0, B = self.rom.cell_model(lo)
        inner = ReducedNewton(rm, self.solver)
        if from_state and self.u is not None:
            u, du, p = self.u, self.dU, self.p_kpa
        else:
            u, du, p = self.rom.corner_state(near)
        inner.q = B.T @ (u - u0)
        inner.p_kpa, inner.gscale = np.asarray(p, float).copy(), 1.0
        inner._dq_dp = None if du is None else B.T @ du
        return inner

    def solve(
        self, p_kpa, with_sensitivity: bool = False, predictor: bool = True, increments: int | None = None
    ) -> RomResult:
        """Solve at p_kpa (N,) kPa in the box holding it, from the current state (retried from
        the box's nearest corner state if that fails). Converged: ``res.q`` is the full
        displacement (ndof,) mm, ``res.dq_dp`` (ndof, N) mm/kPa; else ``res.q`` is the last
        converged displacement (zeros before any)."""
        t0 = time.perf_counter()
        p = np.asarray(p_kpa, float)
        lo, near = self.rom.cell(p)
        inner = self._inner if lo == self._key and self._inner is not None else self._start(lo, near, from_state=True)
        res = inner.solve(p, with_sensitivity, predictor, increments)
        if not res.converged and self.u is not None:
            inner = self._start(lo, near, from_state=False)
            res = inner.solve(p, with_sensitivity, predictor, increments)
        if res.converged:
            _, u0, B = self.rom.cell_model(lo)
            self.u = u0 + B @ res.q
            self.dU = B @ res.dq_dp if res.dq_dp is not None else None
            self.p_kpa, self._key, self._inner = p.copy(), lo, inner
            res.q = self.u.copy()
            res.dq_dp = self.dU
        elif self.u is not None:
            res.q = self.u.copy()
        else:
            res.q = np.zeros(self.rom.n)
        res.seconds = time.perf_counter() - t0
        return res
