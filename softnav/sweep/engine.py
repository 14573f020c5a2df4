"""The sweep engine: continuation scheduling, crash-safe journal, retries, final HDF5.

Order (see ``grid.predecessor``): the spine column (i, 0) is a chain from rest; every
row (i, j>0) is a chain that starts at its spine point, so up to n rows run at once.
Each point starts from its predecessor's converged state with the tangent predictor
and one load increment (Newton cuts back on its own). A point that fails is retried
from the other neighbour (i-1, j) with 4 increments and no predictor, then from rest
with the configured increments; only then it is recorded as not converged.

Journal (never lose work): ``<output>.parts/`` holds ``manifest.json`` (config and mesh
hashes, the grid) and one ``pNNNNN.npz`` per finished point (results + converged
state), each written to a temporary name and renamed, so a SIGKILL at any moment leaves
only whole files. ``--resume`` reloads them and recomputes only the points that were in
flight. The final sweep.h5 is assembled from the journal by streaming (one point in
memory at a time) into a temporary file that is renamed into place; then the journal
is removed.
"""

from __future__ import annotations

import heapq
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from softnav import __version__
from softnav.config import Config
from softnav.errors import ConfigError, InputError
from softnav.hashing import sections_hash
from softnav.io import schema
from softnav.sweep import grid, holdout
from softnav.sweep.journal import OPTIONAL_KEYS, RESULT_KEYS, Journal
from softnav.sweep.worker import _peak_rss_mb

log = logging.getLogger(__name__)


#: the config sections a sweep depends on (its ``config_sha256``, softnav.hashing.sections_hash)
SWEEP_SECTIONS = ("robot", "solver", "sweep")


def sweep_hash(cfg: Config) -> str:
    """The ``config_sha256`` of a sweep of ``cfg``: the hash of :data:`SWEEP_SECTIONS`."""
    return sections_hash(cfg, SWEEP_SECTIONS)


def _task_config(cfg: Config) -> str:
    return Config.model_validate(
        {"name": "sweep", "robot": cfg.robot, "solver": cfg.solver, "sweep": cfg.sweep}
    ).model_dump_json()


def _progress(total: int, initial: int, enabled: bool | None):
    """None: a rich progress bar on a terminal, else plain lines on stderr (every 5 %);
    True: the bar; False: silent."""
    if enabled is False:
        return lambda *args, **kwargs: None
    tty = sys.stderr.isatty() if enabled is None else enabled
    if tty:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        prog = Progress(
            TextColumn("sweep"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[failed]} failed, {task.fields[rate]:.2f} pts/s"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            transient=False,
        )
        prog.start()
        tid = prog.add_task("sweep", total=total, completed=initial, failed=0, rate=0.0)

        def update_bar(done, failed, rate, final=False):
            prog.update(tid, completed=done, failed=failed, rate=rate)
            if final:
                prog.stop()

        return update_bar
    state = {"next": 0.0}

    def update(done, failed, rate, final=False):
        frac = done / max(total, 1)
        if final or frac >= state["next"]:
            eta = (total - done) / rate if rate > 0 else float("nan")
            print(
                f"sweep: {done}/{total} points, {failed} failed, {rate:.2f} pts/s, ETA {eta:.0f} s",
                file=sys.stderr,
                flush=True,
            )
            state["next"] = frac + 0.05

    return update


def run_sweep(
    cfg: Config,
    output: str | Path,
    executor=None,
    resume: bool = True,
    progress: bool | None = False,
    workers: int | None = None,
    scheduler: str | None = None,
    on_mismatch: str = "refuse",
    table_error: bool = True,
) -> dict:
    """Run (or resume) the sweep of ``cfg`` into ``output``; returns a summary dict.

    ``on_mismatch``: what to do with an existing output or journal made from another
    config or mesh: "refuse" (the CLI: an InputError naming which differs) or "restart"
    (``softnav run``, which has already decided the stage is stale). ``table_error``: compute
    the table's error at the held-out points (off for a sector sweep's part file, whose one
    face is no table: the merged file's is computed). An ``executor`` passed in is the
    caller's to close (a sector sweep runs all its parts on one); one made here is closed here."""
    from softnav.mesh.build import build_mesh
    from softnav.sweep.executors import executor_for

    output = Path(output)
    t_start = time.perf_counter()
    levels = grid.grid_levels(cfg)
    P, ij = grid.grid_pressures(cfg, levels)
    chash = sweep_hash(cfg)
    mesh = build_mesh(cfg.robot)
    mhash = schema.mesh_sha256(mesh)
    mirror = _mirror_plan(cfg, mesh, ij)
    _check_writable(output)
    if output.exists() and resume:
        stamp = schema.read_stamp(output, "sweep")
        old_c, old_m = stamp.config_sha256, stamp.attrs.get("mesh_sha256")
        if on_mismatch == "refuse" or (old_c == chash and old_m == mhash):
            _refuse_mismatch(output, old_c, old_m, chash, mhash)
            return {"output": str(output), "up_to_date": True, "n_points": len(P)}
    journal = Journal(output)
    manifest = {
        "config_sha256": chash,
        "mesh_sha256": mhash,
        "levels_kpa": levels.tolist(),
        "n_points": len(P),
        "softnav_version": __version__,
    }
    _open_journal(journal, manifest, resume, on_mismatch)
    plan = _ChainPlan(cfg, journal, P, ij, len(levels), skip=set(mirror))
    n_resumed = len(plan.done)
    n_solve = len(P) - len(mirror)
    update = _progress(n_solve, n_resumed, progress)
    H = holdout.holdout_pressures(cfg, levels)
    with executor_for(executor, workers, scheduler) as ex:
        peak_worker, loop_s = _drive(ex, plan, journal, update)
        n_new = len(plan.done) - n_resumed
        update(len(plan.done), len(plan.failed), n_new / max(loop_s, 1e-9), final=True)
        t_hold = time.perf_counter()
        _drive_holdout(ex, plan, H)
        hold_s = time.perf_counter() - t_hold

    attrs = {
        "config_sha256": chash,
        "mesh_sha256": mhash,
        "u_max_kpa": cfg.robot.u_max_kpa,
        "n_chambers": cfg.robot.geometry.n_chambers,
        "grid_levels_kpa": levels,
        "chambers_swept": np.asarray(cfg.sweep.chambers),
        "n_grid": len(P),
        "n_solved": n_solve,
        "n_failed": len(plan.failed),
        "executor": ex.name,
        "workers": ex.workers,
    }
    n_copies = assemble(output, journal, P, cfg, attrs, mirror, mesh, H, table_error)
    errors = holdout_attrs(output)
    shutil.rmtree(journal.dir, ignore_errors=True)
    return {
        "output": str(output),
        "up_to_date": False,
        "n_points": int(n_solve),
        "n_failed": len(plan.failed),
        "n_resumed": n_resumed,
        "n_computed": n_new,
        "n_derived": n_copies,
        "n_samples": int(len(P) + n_copies - len(mirror)),  # mirrored rows are grid rows
        "loop_seconds": loop_s,
        "wall_seconds": time.perf_counter() - t_start,
        "points_per_second": n_new / max(loop_s, 1e-9),
        "holdout_seconds": hold_s,
        **errors,
        "executor": ex.name,
        "workers": ex.workers,
        "peak_rss_parent_mb": _peak_rss_mb(),
        "peak_rss_worker_mb": peak_worker,
    }


def _mirror_plan(cfg: Config, mesh, ij: np.ndarray) -> dict[int, int]:
    """{grid row: the solved row it mirrors} when ``sweep.symmetry_copies`` (else {}).

    The copies are exact only for a mesh that maps onto itself under the rotation by
    360/N deg and under the mirror across the plane bisecting the swept chambers (the
    dihedral symmetry D_N of the cross-section: softnav's builder makes one whenever the
    chambers are equal); that is checked here, node by node, and a mesh that breaks it is
    a ConfigError, never a wrong copy."""
    if not cfg.sweep.symmetry_copies:
        return {}
    N, chambers = cfg.robot.geometry.n_chambers, cfg.sweep.chambers
    if not grid.mesh_invariant(mesh, grid.rotation_z(2.0 * np.pi / N)) or not grid.mesh_invariant(
        mesh, grid.mirror_matrix(N, chambers)
    ):
        raise ConfigError(
            "sweep.symmetry_copies = true, but the robot's mesh is not symmetric under the rotation by "
            f"360/{N} deg and the mirror between chambers {list(chambers)}: set sweep.symmetry_copies: false"
        )
    return grid.mirror_sources(ij)


def _check_writable(output: Path) -> None:
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        if not os.access(output.parent, os.W_OK):
            raise PermissionError(output.parent)
    except OSError as exc:
        raise InputError(f"{output}: cannot write here ({exc})") from None


def _open_journal(journal: Journal, manifest: dict, resume: bool, on_mismatch: str) -> None:
    """Keep a journal of the same config and mesh (resume), start a new one, or refuse."""
    chash, mhash = manifest["config_sha256"], manifest["mesh_sha256"]
    if journal.dir.exists() and not resume:
        shutil.rmtree(journal.dir)
    if journal.dir.exists():
        try:
            old = json.loads((journal.dir / "manifest.json").read_text())
        except (OSError, ValueError):
            raise InputError(f"{journal.dir}: journal without a readable manifest; rerun with --restart") from None
        if on_mismatch == "restart" and (old.get("config_sha256"), old.get("mesh_sha256")) != (chash, mhash):
            log.info("%s: from another config or mesh; starting over", journal.dir)
            shutil.rmtree(journal.dir)
        else:
            _refuse_mismatch(journal.dir, old.get("config_sha256"), old.get("mesh_sha256"), chash, mhash)
    if not journal.dir.exists():
        journal.dir.mkdir(parents=True)
        tmp = journal.dir / ".manifest.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, journal.dir / "manifest.json")


class _ChainPlan:
    """Which chains remain (spine point i, or row i) and where each starts, given the
    points already journaled (``done``) and those that failed."""

    def __init__(self, cfg: Config, journal: Journal, P: np.ndarray, ij: np.ndarray, n: int, skip=()) -> None:
        self.P, self.n, self.journal = P, n, journal
        self.skip = set(skip)  # grid rows not solved (mirror images of solved ones)
        self.done = {m for m in journal.done() if m < len(P)}  # held-out points follow the grid's
        self.failed = {m for m in self.done if not journal.read(m)["converged"]}
        self.index = {(int(a), int(b)): m for m, (a, b) in enumerate(ij)}
        self.config_json = _task_config(cfg)
        self.store_disp = cfg.sweep.store_displacements

    def _alternate(self, a: int, b: int) -> int | None:
        q = grid.alternate(a, b)
        return None if q is None or self.index[q] in self.skip else self.index[q]

    def initial(self) -> list:
        """The chains that can start now, as a heap of (priority, i, kind)."""
        heap: list = []
        spine_done = [self.index[(i, 0)] in self.done for i in range(self.n)]
        for i in range(self.n):
            if not spine_done[i] and (i == 0 or spine_done[i - 1]):
                heapq.heappush(heap, (0, i, "spine"))
            if spine_done[i]:
                heapq.heappush(heap, (1, i, "row"))
        return heap

    def task(self, kind: str, i: int) -> dict:
        """The not-yet-done points of spine point i or of row i, and where they start."""
        index, done, failed, n = self.index, self.done, self.failed, self.n
        if kind == "spine":
            pts = [(i, 0)] if index[(i, 0)] not in done else []
            start = index[(i - 1, 0)] if i > 0 else None
        else:
            pts = [(i, j) for j in range(1, n) if index[(i, j)] not in done and index[(i, j)] not in self.skip]
            first = pts[0][1] if pts else n
            starts = [index[(i, j)] for j in range(first - 1, -1, -1) if index[(i, j)] not in failed]
            start = starts[0] if starts else None
        if start is not None and start in failed:
            start = None
        return {
            "config_json": self.config_json,
            "journal_dir": str(self.journal.dir),
            "start_index": start,
            "store_displacement": self.store_disp,
            "points": [
                {"index": index[q], "pressure_kpa": self.P[index[q]], "alternate": self._alternate(*q)} for q in pts
            ],
        }

    def record(self, summary: dict) -> None:
        self.done.add(summary["index"])
        if not summary["converged"]:
            self.failed.add(summary["index"])
            log.warning(
                "point %d %s did not converge: %s (residual %.3g)",
                summary["index"],
                self.P[summary["index"]].tolist(),
                summary["message"],
                summary["residual"],
            )


def _drive(executor, plan: _ChainPlan, journal: Journal, update) -> tuple[float, float]:
    """Submit the chains as they become ready until all are done; returns (peak worker
    RSS MB, loop seconds). The caller closes the executor."""
    heap = plan.initial()
    in_flight: dict = {}
    n_start, peak_worker, n = len(plan.done), 0.0, plan.n
    t_loop = time.perf_counter()
    while heap or in_flight:
        while heap and len(in_flight) < max(1, executor.workers):
            _, i, kind = heapq.heappop(heap)
            task = plan.task(kind, i)
            if task["points"]:
                in_flight[executor.submit(task)] = (kind, i)
            elif kind == "spine":
                if i + 1 < n:
                    heapq.heappush(heap, (0, i + 1, "spine"))
                heapq.heappush(heap, (1, i, "row"))
        for handle, summaries in executor.wait_any(timeout=0.5):
            kind, i = in_flight.pop(handle)
            for s in summaries:
                peak_worker = max(peak_worker, s.get("peak_rss_mb", 0.0))
                plan.record(s)
            if kind == "spine":
                if i + 1 < n:
                    heapq.heappush(heap, (0, i + 1, "spine"))
                heapq.heappush(heap, (1, i, "row"))
        n_now = len(plan.done)
        update(n_now, len(plan.failed), (n_now - n_start) / max(time.perf_counter() - t_loop, 1e-9))
    return peak_worker, time.perf_counter() - t_loop


def holdout_tasks(plan: _ChainPlan, H: np.ndarray) -> list[dict]:
    """One task per held-out pressure not yet journaled (index ``len(P) + h``), each from the
    nearest converged solved grid point (the continuation's start; from rest if none)."""
    n_grid = len(plan.P)
    solved = np.array(sorted(m for m in plan.done if m not in plan.failed and m not in plan.skip), dtype=int)
    done = plan.journal.done()
    tasks = []
    for h, p in enumerate(H):
        index = n_grid + h
        if index in done:
            continue
        start = None
        if solved.size:
            start = int(solved[np.argmin(np.linalg.norm(plan.P[solved] - p, axis=1))])
        tasks.append(
            {
                "config_json": plan.config_json,
                "journal_dir": str(plan.journal.dir),
                "start_index": start,
                "store_displacement": False,
                "points": [{"index": index, "pressure_kpa": p, "alternate": None}],
            }
        )
    return tasks


def _drive_holdout(executor, plan: _ChainPlan, H: np.ndarray) -> None:
    """Solve the held-out pressures ``H`` (journaled after the grid's points)."""
    pending = holdout_tasks(plan, H)
    in_flight: set = set()
    while pending or in_flight:
        while pending and len(in_flight) < max(1, executor.workers):
            in_flight.add(executor.submit(pending.pop()))
        for handle, summaries in executor.wait_any(timeout=0.5):
            in_flight.discard(handle)
            for s in summaries:
                if not s["converged"]:
                    where = H[s["index"] - len(plan.P)].tolist()
                    log.warning("held-out point %s did not converge: %s", where, s["message"])


def _refuse_mismatch(where, old_c, old_m, chash, mhash) -> None:
    if old_m != mhash:
        raise InputError(
            f"{where}: made from a different mesh (mesh_sha256 {str(old_m)[:12]} != {mhash[:12]}); "
            "use --restart to recompute"
        )
    if old_c != chash:
        raise InputError(
            f"{where}: made from a different config (robot/solver/sweep sha256 {str(old_c)[:12]} "
            f"!= {chash[:12]}); use --restart to recompute"
        )


def _drop_absent(samples: dict) -> None:
    """A sweep whose solves gave no compliance (an older journal) stores none."""
    for k in [k for k in OPTIONAL_KEYS if not np.isfinite(samples[k]).any()]:
        del samples[k]


def assemble(
    output: Path,
    journal: Journal,
    P: np.ndarray,
    cfg: Config,
    attrs: dict,
    mirror=None,
    mesh=None,
    H=None,
    table_error: bool = True,
) -> int:
    """Stream the journal into sweep.h5: the grid rows (solved, or the mirror image of a
    solved row), then the rotational symmetry copies; the held-out points ``H`` (journaled
    after the grid) and the table's error there. Returns the number of derived rows."""
    N = P.shape[1]
    mirror = mirror or {}
    copies = grid.symmetry_copies(P, N) if cfg.sweep.symmetry_copies else []
    M = len(P) + len(copies)
    spec = {
        k: (np.dtype(dt), tuple(N if s == "N" else int(s) for s in shape))
        for k, (dt, shape) in {**schema.SWEEP_FIELDS, **schema.COMPLIANCE_FIELDS}.items()
    }
    samples = {k: np.full((M, *shape), np.nan if dt.kind == "f" else 0, dtype=dt) for k, (dt, shape) in spec.items()}
    n_nodes = None
    for m in range(len(P)):
        if m in mirror:
            continue
        d = journal.read(m)
        samples["pressure_kpa"][m] = P[m]
        samples["converged"][m] = d["converged"]
        samples["source_index"][m] = m
        samples["newton_iterations"][m] = d["newton_iterations"]
        samples["residual"][m] = d["residual"]
        samples["solve_seconds"][m] = d["solve_seconds"]
        if d["converged"]:
            for k in RESULT_KEYS + tuple(k for k in OPTIONAL_KEYS if k in d):
                samples[k][m] = d[k]
            n_nodes = d["state.u"].shape[0]
    if mirror:
        Mx, cperm = grid.mirror_matrix(N, cfg.sweep.chambers), grid.mirror_chambers(N, cfg.sweep.chambers)
        for m, src_m in mirror.items():
            src = {key: samples[key][src_m] for key in samples}
            img = grid.mirror_sample(src, Mx, cperm) if src["converged"] else dict(src, pressure_kpa=P[m])
            for key in samples:
                samples[key][m] = img[key]
            samples["derived"][m] = samples["mirrored"][m] = True
            samples["source_index"][m] = src_m
            samples["rotation_steps"][m] = 0
            samples["newton_iterations"][m] = 0
            samples["solve_seconds"][m] = 0.0
    for r, (m, steps) in enumerate(copies):
        row = len(P) + r
        src = {key: samples[key][m] for key in samples}
        rot = (
            grid.rotate_sample(src, steps, N)
            if src["converged"]
            else dict(src, pressure_kpa=np.roll(src["pressure_kpa"], steps))
        )
        for key in samples:
            samples[key][row] = rot[key]
        samples["derived"][row] = True
        samples["mirrored"][row] = False  # a rotation of grid row m (which may be a mirror image)
        samples["source_index"][row] = m
        samples["rotation_steps"][row] = steps
        samples["newton_iterations"][row] = 0  # docs/schema.md: 0 for copies
        samples["solve_seconds"][row] = 0.0
    _drop_absent(samples)
    displacement: _DispStream | None = None
    if cfg.sweep.store_displacements and n_nodes is not None:
        displacement = _DispStream(journal, len(P), n_nodes, mirror, cfg, mesh)
    hold = read_holdout(journal, len(P), np.zeros((0, N)) if H is None else H)
    if table_error:
        attrs = {**attrs, **attach_errors(samples, hold)}
    data = schema.SweepData(samples=samples, attrs=attrs, displacement_mm=displacement, holdout=hold)
    schema.write_sweep(output, data)
    return len(copies) + len(mirror)


def holdout_attrs(output: Path) -> dict:
    """The held-out table error attributes (schema.HOLDOUT_ATTRS) of a written sweep.h5."""
    written = schema.read_stamp(output, "sweep").attrs
    return {k: written[k] for k in schema.HOLDOUT_ATTRS if k in written}


def read_holdout(journal: Journal, n_grid: int, H: np.ndarray) -> dict:
    """The /holdout datasets of the journaled held-out points (``n_grid + h``), errors NaN."""
    out = schema.empty_holdout(H.shape[1])
    rows = []
    for h, p in enumerate(H):
        d = journal.read(n_grid + h)
        row = {name: np.full(out[name].shape[1:], np.nan) for name in out}
        row.update(pressure_kpa=p, converged=d["converged"], newton_iterations=d["newton_iterations"])
        if d["converged"]:
            row.update({k: d[k] for k in ("tip_position_mm", "tip_axis", "dpos_du", "daxis_du")})
        rows.append(row)
    if rows:
        out = {name: np.array([r[name] for r in rows], dtype=out[name].dtype) for name in out}
    return out


def attach_errors(samples: dict, hold: dict) -> dict:
    """Fill the table's error into ``hold`` (in place) and return its summary attributes
    (none when the samples make no table: a sector sweep's part file)."""
    errors = holdout.table_errors(samples, hold)
    if errors is None:
        return {}
    hold["table_position_error_mm"], hold["table_axis_error_deg"] = errors
    return holdout.summary(*errors)


class _DispStream:
    """Rows of /samples/displacement_mm (one per grid row) read one at a time from the
    journal; a mirrored row is its source's field seen in the mirror, u'_a = M u_perm[a]."""

    def __init__(self, journal: Journal, n: int, n_nodes: int, mirror=None, cfg=None, mesh=None):
        self.journal, self.shape, self.mirror = journal, (n, n_nodes, 3), mirror or {}
        if self.mirror:
            assert cfg is not None and mesh is not None
            self.M = grid.mirror_matrix(cfg.robot.geometry.n_chambers, cfg.sweep.chambers)
            perm = grid.node_map(np.asarray(mesh.points, float), self.M)
            assert perm is not None  # checked by _mirror_plan
            self.perm = perm

    def _solved(self, m: int) -> np.ndarray:
        d = self.journal.read(m)
        return d["displacement_mm"] if "displacement_mm" in d else np.full(self.shape[1:], np.nan, "f4")

    def rows(self):
        for m in range(self.shape[0]):
            if m in self.mirror:
                u = self._solved(self.mirror[m])
                yield m, (u[self.perm] @ self.M.T).astype("f4")
            else:
                yield m, self._solved(m)
