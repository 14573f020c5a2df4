"""The sweep of a robot that is not N-fold symmetric: every sector solved, none copied.

The engine (:mod:`softnav.sweep.engine`) solves the grid of two chambers (one sector);
for the symmetric model the other sectors are its rotated copies. A fabricated robot
(``plant.robot`` with per-chamber deviations, :mod:`softnav.plant.deviations`) has no
such symmetry, so :func:`run_sector_sweeps` runs the engine once per sector (chambers
k, k+1) into hidden sibling files (each with its own resumable journal), then merges
them into one sweep.h5 (:func:`merge_sweeps`): the rows of every sector, the shared
single-chamber axes once. The part files are removed only after the merged file is in
place, so an interrupted run loses nothing (rerun resumes the sectors). The held-out
points are shared out between the parts (:func:`spread_holdout`) and their error is that
of the merged table.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from softnav.config import Config
from softnav.hashing import content_hash
from softnav.io import schema

__all__ = ["merge_sweeps", "run_sector_sweeps", "sector_path"]

log = logging.getLogger(__name__)


def sector_path(output: Path, k: int) -> Path:
    """The hidden part file of sector ``k`` beside ``output`` (skipped by folder hashes)."""
    return output.with_name(f".{output.stem}.sector{k}{output.suffix}")


def run_sector_sweeps(cfgs: list[Config], output: str | Path, **kwargs) -> dict:
    """Run the sector configs ``cfgs`` (:func:`softnav.plant.deviations.sector_configs`) and
    merge them into ``output``; returns the engine's summary keys summed over the sectors.

    Every part runs on one executor (``kwargs``' ``workers`` / ``scheduler``, or its
    ``executor``): worker processes started once, not once per part (the ci truth sweep has 15
    parts; a spawned worker's start, imports and compiled-kernel load cost ~1.6 s of CPU)."""
    from softnav.sweep.engine import run_sweep, sweep_hash
    from softnav.sweep.executors import executor_for

    output = Path(output)
    cfgs = spread_holdout(cfgs)
    parts = [sector_path(output, k) for k in range(len(cfgs))]
    given = kwargs.pop("executor", None)
    with executor_for(given, kwargs.pop("workers", None), kwargs.pop("scheduler", None)) as executor:
        summaries = [run_sweep(c, p, executor=executor, table_error=False, **kwargs) for c, p in zip(cfgs, parts)]
    chash = content_hash([sweep_hash(c) for c in cfgs])
    n_rows = merge_sweeps(parts, output, chash)
    for p in parts:
        p.unlink(missing_ok=True)
    from softnav.sweep.engine import holdout_attrs

    out: dict = {"output": str(output), "up_to_date": False, "n_samples": n_rows, "n_derived": 0}
    out.update(holdout_attrs(output))
    for key in ("n_points", "n_failed", "n_resumed", "n_computed", "loop_seconds", "wall_seconds"):
        out[key] = sum(s.get(key, 0) for s in summaries)
    out["points_per_second"] = float(out["n_computed"]) / max(float(out["loop_seconds"]), 1e-9)
    for key in ("executor", "workers", "peak_rss_parent_mb", "peak_rss_worker_mb"):
        out[key] = summaries[-1].get(key, 0)
    return out


def spread_holdout(cfgs: list[Config]) -> list[Config]:
    """The part configs with the held-out points shared out: ``sweep.holdout_points`` of the
    first, ceil(H / parts) each (so the merged file holds about H, not H per part), part k
    drawing with ``holdout_seed + k`` (its points differ from the others')."""
    total = cfgs[0].sweep.holdout_points
    per = -(-total // len(cfgs)) if total else 0
    out = []
    for k, c in enumerate(cfgs):
        sweep = c.sweep.model_copy(update={"holdout_points": per, "holdout_seed": c.sweep.holdout_seed + k})
        out.append(c.model_copy(update={"sweep": sweep}))
    return out


def merge_sweeps(parts: list[Path], output: Path, config_sha256: str) -> int:
    """One sweep.h5 from the sector sweeps ``parts``: their rows in order, a pressure vector
    already present (the shared single-chamber axis, the rest point) dropped. Displacements
    are kept when every part has them. Returns the number of rows."""
    datas = [schema.read_sweep(p, displacements=True) for p in parts]
    seen: set[tuple] = set()
    keep: list[tuple[int, int]] = []
    for d_i, d in enumerate(datas):
        for m, p in enumerate(d.samples["pressure_kpa"]):
            row = tuple(np.round(np.asarray(p, float), 9))
            if row not in seen:
                seen.add(row)
                keep.append((d_i, m))
    samples = {
        name: np.array([datas[d_i].samples[name][m] for d_i, m in keep]).reshape(
            (len(keep), *datas[0].samples[name].shape[1:])
        )
        for name in schema.SWEEP_FIELDS
    }
    # a part with symmetry copies (a symmetric model's layer) keeps its copies' sources
    # (rows of the merged file) and, like every sweep, displacements for its grid rows only
    # (rotation_steps 0, the part's first rows: schema.grid_rows)
    merged = {km: i for i, km in enumerate(keep)}
    samples["source_index"] = np.array(
        [merged.get((d_i, int(datas[d_i].samples["source_index"][m])), i) for i, (d_i, m) in enumerate(keep)]
    )
    disp = None
    if all(d.displacement_mm is not None for d in datas):
        grid = [(d_i, m) for d_i, m in keep if datas[d_i].samples["rotation_steps"][m] == 0]
        disp = np.stack([datas[d_i].displacement_mm[m] for d_i, m in grid])
    attrs = dict(datas[0].attrs)
    for key in ("kind", "schema_version", "softnav_version", *schema.HOLDOUT_ATTRS):
        attrs.pop(key, None)
    attrs.update(
        config_sha256=config_sha256,
        mesh_sha256=datas[0].attrs.get("mesh_sha256", ""),
        chambers_swept=np.arange(int(attrs.get("n_chambers", len(parts)))),
        sectors_solved=len(parts),
        n_grid=len(keep),  # every row is a solved grid row (no mirror or rotation copies)
        n_solved=len(keep),
        n_failed=int(sum(int(d.attrs.get("n_failed", 0)) for d in datas)),
    )
    # every part's held-out points, and the error of the merged table there
    from softnav.sweep.engine import attach_errors

    hold = {
        name: np.concatenate([np.asarray(d.holdout[name]) for d in datas if d.holdout is not None])
        for name in schema.HOLDOUT_FIELDS
    }
    attrs.update(attach_errors(samples, hold))
    schema.write_sweep(output, schema.SweepData(samples=samples, attrs=attrs, displacement_mm=disp, holdout=hold))
    log.info("merged %d sector sweeps into %s (%d rows)", len(parts), output, len(keep))
    return len(keep)
