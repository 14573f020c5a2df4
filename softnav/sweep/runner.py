"""The sweep: continuation scheduling, crash-safe journal, retries, final HDF5.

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

import hashlib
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
from softnav.errors import InputError
from softnav.io import schema
from softnav.sweep import grid

log = logging.getLogger(__name__)

RESULT_KEYS = ("tip_position_mm", "tip_axis", "tip_rotation", "bending_deg", "steering_deg",
               "dpos_du", "daxis_du", "chamber_volume_mm3")
STATE_KEYS = ("u", "state_u", "state_p", "state_J", "dU", "pressure_kpa")


def sweep_hash(cfg: Config) -> str:
    """sha256 of the normalised sections a sweep depends on (robot, solver, sweep)."""
    blob = json.dumps({k: cfg.model_dump(mode="json")[k] for k in ("robot", "solver", "sweep")},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _task_config(cfg: Config) -> str:
    return Config.model_validate({"name": "sweep", "robot": cfg.robot, "solver": cfg.solver,
                                  "sweep": cfg.sweep}).model_dump_json()


class Journal:
    def __init__(self, output: Path):
        self.dir = output.with_name(output.name + ".parts")

    def path(self, index: int) -> Path:
        return self.dir / f"p{index:05d}.npz"

    def write(self, result: dict) -> None:
        arrays = {"converged": np.bool_(result["converged"])}
        for k in ("newton_iterations", "residual", "solve_seconds", "pressure_kpa"):
            arrays[k] = np.asarray(result[k])
        arrays["attempts"] = np.asarray(result.get("attempts", 1))
        if result["converged"]:
            for k in RESULT_KEYS:
                arrays[k] = np.asarray(result[k])
            for k in STATE_KEYS:
                arrays["state." + k] = np.asarray(result["state"][k])
            if "displacement_mm" in result:
                arrays["displacement_mm"] = result["displacement_mm"]
        final = self.path(result["index"])
        tmp = final.with_name(f".{final.stem}.tmp-{os.getpid()}.npz")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)

    def read(self, index: int) -> dict:
        try:
            with np.load(self.path(index)) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{self.path(index)}: damaged journal entry ({exc}); rerun with --restart") from None
        d["converged"] = bool(d["converged"])
        return d

    def state(self, index: int) -> dict | None:
        d = self.read(index)
        if not d["converged"]:
            return None
        return {k: d["state." + k] for k in STATE_KEYS}

    def done(self) -> set[int]:
        if not self.dir.exists():
            return set()
        return {int(p.stem[1:]) for p in self.dir.glob("p*.npz")}


def _progress(total: int, initial: int, enabled: bool | None):
    """A rich progress bar on a terminal, else plain log lines (every 5 %)."""
    tty = sys.stderr.isatty() if enabled is None else enabled
    if tty:
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        prog = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[failed]} failed, {task.fields[rate]:.2f} pts/s"),
                        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), transient=False)
        prog.start()
        tid = prog.add_task("sweep", total=total, completed=initial, failed=0, rate=0.0)

        def update(done, failed, rate, final=False):
            prog.update(tid, completed=done, failed=failed, rate=rate)
            if final:
                prog.stop()

        return update
    state = {"next": 0.0}

    def update(done, failed, rate, final=False):
        frac = done / max(total, 1)
        if final or frac >= state["next"]:
            eta = (total - done) / rate if rate > 0 else float("nan")
            print(f"sweep: {done}/{total} points, {failed} failed, {rate:.2f} pts/s, ETA {eta:.0f} s",
                  file=sys.stderr, flush=True)
            state["next"] = frac + 0.05

    return update


def run_sweep(cfg: Config, output: str | Path, executor=None, resume: bool = True,
              progress: bool | None = False, workers: int | None = None, scheduler: str | None = None) -> dict:
    """Run (or resume) the sweep of ``cfg`` into ``output``; returns a summary dict."""
    from softnav.mesh.build import build_mesh
    from softnav.sweep.executors import make_executor

    output = Path(output)
    t_start = time.perf_counter()
    levels = grid.grid_levels(cfg)
    P, ij = grid.grid_pressures(cfg, levels)
    n = len(levels)
    N = cfg.robot.geometry.n_chambers
    chash = sweep_hash(cfg)
    mhash = schema.mesh_sha256(build_mesh(cfg.robot))
    journal = Journal(output)

    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        if not os.access(output.parent, os.W_OK):
            raise PermissionError(output.parent)
    except OSError as exc:
        raise InputError(f"{output}: cannot write here ({exc})") from None

    if output.exists() and resume:
        with schema.open_checked(output, "sweep") as f:
            old_c, old_m = f.attrs.get("config_sha256"), f.attrs.get("mesh_sha256")
        _refuse_mismatch(output, old_c, old_m, chash, mhash)
        return {"output": str(output), "up_to_date": True, "n_points": int(len(P))}

    manifest = {"config_sha256": chash, "mesh_sha256": mhash, "levels_kpa": levels.tolist(),
                "n_points": int(len(P)), "softnav_version": __version__}
    if journal.dir.exists() and not resume:
        shutil.rmtree(journal.dir)
    if journal.dir.exists():
        try:
            old = json.loads((journal.dir / "manifest.json").read_text())
        except (OSError, ValueError):
            raise InputError(f"{journal.dir}: journal without a readable manifest; rerun with --restart") from None
        _refuse_mismatch(journal.dir, old.get("config_sha256"), old.get("mesh_sha256"), chash, mhash)
    else:
        journal.dir.mkdir(parents=True)
        tmp = journal.dir / ".manifest.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, journal.dir / "manifest.json")

    done = journal.done()
    n_resumed = len(done)
    index = {(int(a), int(b)): m for m, (a, b) in enumerate(ij)}
    failed = {m for m in done if not journal.read(m)["converged"]}

    # dependents of each point (its successors in the continuation order)
    deps: dict[int, list[int]] = {m: [] for m in range(len(P))}
    pred: dict[int, int | None] = {}
    for m, (a, b) in enumerate(ij):
        q = grid.predecessor(int(a), int(b))
        pred[m] = None if q is None else index[q]
        if q is not None:
            deps[index[q]].append(m)

    states: dict[int, dict | None] = {}  # start states for not-yet-submitted dependents
    heap: list = []

    def start_state(m):
        q = pred[m]
        if q is None:
            return None
        if q not in states:
            states[q] = journal.state(q) if q not in failed else _inherited(q)
        return states[q]

    def _inherited(q):  # a failed point passes on the state it started from
        p = pred[q]
        while p is not None and p in failed:
            p = pred[p]
        return None if p is None else journal.state(p)

    def push(m):
        a, b = ij[m]
        heapq.heappush(heap, ((0 if b == 0 else 1), int(a), int(b), m))

    for m in range(len(P)):
        if m not in done and (pred[m] is None or pred[m] in done):
            push(m)

    if executor is None:
        executor = make_executor(workers, scheduler)
    own_executor = True
    config_json = _task_config(cfg)
    store_disp = cfg.sweep.store_displacements
    update = _progress(len(P), len(done), progress)
    in_flight: dict = {}
    n_new = 0
    t_loop = time.perf_counter()

    def submit(m, attempt):
        a, b = (int(x) for x in ij[m])
        task = {"config_json": config_json, "index": m, "pressure_kpa": P[m],
                "store_displacement": store_disp}
        if attempt == 1:
            task["start"] = start_state(m)
            task["start_label"] = "predecessor" if task["start"] is not None else "rest"
        elif attempt == 2:
            alt = grid.alternate(a, b)
            q = index[alt] if alt is not None else None
            if q is None or q not in done or q in failed:
                return submit(m, 3)
            task["start"], task["increments"], task["predictor"] = journal.state(q), 4, False
            task["start_label"] = "alternate"
        else:
            task["start"], task["start_label"] = None, "rest"
        handle = executor.submit(task)
        in_flight[handle] = (m, attempt)

    try:
        while heap or in_flight:
            while heap and len(in_flight) < max(1, executor.workers):
                m = heapq.heappop(heap)[3]
                submit(m, 1)
            for handle, result in executor.wait_any():
                m, attempt = in_flight.pop(handle)
                if not result["converged"] and attempt < 3:
                    log.info("point %d %s: %s; retrying", m, P[m].tolist(), result["message"])
                    submit(m, attempt + 1)
                    continue
                result["attempts"] = attempt
                journal.write(result)
                done.add(m)
                n_new += 1
                if result["converged"]:
                    if deps[m]:
                        states[m] = result["state"]
                else:
                    failed.add(m)
                    log.warning("point %d %s did not converge: %s (residual %.3g)", m, P[m].tolist(),
                                result["message"], result["residual"])
                for d in deps[m]:
                    push(d)
                q = pred[m]  # free the predecessor's state once all its dependents are out
                if q is not None and q in states and all(d in done or d in {x for x, _ in in_flight.values()}
                                                         for d in deps[q]):
                    states.pop(q, None)
                rate = n_new / max(time.perf_counter() - t_loop, 1e-9)
                update(len(done), len(failed), rate)
    except BaseException:
        executor.close(cancel=True)
        own_executor = False
        raise
    finally:
        if own_executor:
            executor.close()
    loop_s = time.perf_counter() - t_loop
    update(len(done), len(failed), n_new / max(loop_s, 1e-9), final=True)

    attrs = {"config_sha256": chash, "mesh_sha256": mhash, "u_max_kpa": cfg.robot.u_max_kpa,
             "n_chambers": N, "grid_levels_kpa": levels, "chambers_swept": np.asarray(cfg.sweep.chambers),
             "n_solved": len(P), "n_failed": len(failed), "executor": executor.name,
             "workers": executor.workers}
    n_copies = assemble(output, journal, P, cfg, attrs)
    shutil.rmtree(journal.dir, ignore_errors=True)
    return {
        "output": str(output), "up_to_date": False, "n_points": int(len(P)), "n_failed": len(failed),
        "n_resumed": n_resumed, "n_computed": n_new, "n_derived": n_copies, "n_samples": int(len(P) + n_copies),
        "loop_seconds": loop_s, "wall_seconds": time.perf_counter() - t_start,
        "points_per_second": n_new / max(loop_s, 1e-9), "executor": executor.name, "workers": executor.workers,
    }


def _refuse_mismatch(where, old_c, old_m, chash, mhash) -> None:
    if old_m != mhash:
        raise InputError(f"{where}: made from a different mesh (mesh_sha256 {str(old_m)[:12]} != {mhash[:12]}); "
                         "use --restart to recompute")
    if old_c != chash:
        raise InputError(f"{where}: made from a different config (robot/solver/sweep sha256 {str(old_c)[:12]} "
                         f"!= {chash[:12]}); use --restart to recompute")


def assemble(output: Path, journal: Journal, P: np.ndarray, cfg: Config, attrs: dict) -> int:
    """Stream the journal into sweep.h5 (solved rows, then derived symmetry copies)."""
    N = P.shape[1]
    copies = grid.symmetry_copies(P, N) if cfg.sweep.symmetry_copies else []
    M = len(P) + len(copies)
    spec = {k: (np.dtype(dt), tuple(N if s == "N" else s for s in shape)) for k, (dt, shape) in schema.SWEEP_FIELDS.items()}
    samples = {k: np.full((M,) + shape, np.nan if dt.kind == "f" else 0, dtype=dt) for k, (dt, shape) in spec.items()}
    n_nodes = None
    disp_rows = []
    for m in range(len(P)):
        d = journal.read(m)
        samples["pressure_kpa"][m] = P[m]
        samples["converged"][m] = d["converged"]
        samples["source_index"][m] = m
        samples["newton_iterations"][m] = d["newton_iterations"]
        samples["residual"][m] = d["residual"]
        samples["solve_seconds"][m] = d["solve_seconds"]
        if d["converged"]:
            for k in RESULT_KEYS:
                samples[k][m] = d[k]
            n_nodes = d["state.u"].shape[0]
    for r, (m, k) in enumerate(copies):
        row = len(P) + r
        src = {key: samples[key][m] for key in samples}
        rot = grid.rotate_sample(src, k, N) if src["converged"] else dict(src, pressure_kpa=np.roll(src["pressure_kpa"], k))
        for key in samples:
            samples[key][row] = rot[key]
        samples["derived"][row] = True
        samples["source_index"][row] = m
        samples["rotation_steps"][row] = k
        samples["solve_seconds"][row] = 0.0
    displacement = None
    if cfg.sweep.store_displacements and n_nodes is not None:
        displacement = _DispStream(journal, len(P), n_nodes)
    schema.write_sweep(output, schema.SweepData(samples=samples, attrs=attrs, displacement_mm=displacement))
    return len(copies)


class _DispStream:
    """Rows of /samples/displacement_mm read one at a time from the journal."""

    def __init__(self, journal: Journal, n: int, n_nodes: int):
        self.journal, self.shape = journal, (n, n_nodes, 3)

    def rows(self):
        for m in range(self.shape[0]):
            d = self.journal.read(m)
            yield m, d["displacement_mm"] if "displacement_mm" in d else np.full(self.shape[1:], np.nan, "f4")
