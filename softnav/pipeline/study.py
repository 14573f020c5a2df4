"""``softnav study STUDY.yaml``: variants of a base config through the cached stages.

Every variant runs in its own folder ``results/studies/NAME/<label>/``; stage outputs live
in the content-addressed cache (``results/cache/<stage>/<key>/``), so variants that agree
on everything a stage depends on (for example the robot, solver and sweep sections for
the sweep) share one run. Variants run serially, on local processes (spawn) or on a Dask
cluster; each variant's own sweep then runs serially so the machine is not oversubscribed.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from softnav._optional import require
from softnav.config import Config
from softnav.pipeline.model import StudyFile, load_study, study_variants
from softnav.pipeline.runner import RunOptions, default_registry, run_stages
from softnav.stages.base import Stage

log = logging.getLogger(__name__)

#: the statistics tabulated and plotted for each variant
TABLE_STATS = ("error_mean_mm", "error_std_mm", "error_rms_mm", "error_p95_mm", "error_max_mm", "within_10mm_fraction")
#: the same for the plant's true pointing error (track.h5 ``true_error_mm``), tabulated only
TRUE_STATS = ("true_error_rms_mm", "true_error_p95_mm", "true_error_max_mm")


def resolve_registry(registry: Mapping[str, Stage] | str | None) -> Mapping[str, Stage]:
    """A registry object, or ``"module:attribute"`` (importable in worker processes), or None
    for the real stages."""
    if registry is None:
        return default_registry()
    if isinstance(registry, str):
        import importlib

        module, _, attr = registry.partition(":")
        return getattr(importlib.import_module(module), attr)
    return registry


def run_variant(
    payload: dict, registry: Mapping[str, Stage] | str | None = None, echo: Callable[[str], None] | None = None
) -> dict:
    """One variant (top-level and picklable for process pools and Dask): run its stages,
    return {label, status, stages, log, and the track statistics when a track ran}."""
    from softnav.errors import SoftnavError

    registry = resolve_registry(registry)
    label = payload["label"]
    lines: list[str] = []

    def emit(line: str) -> None:
        lines.append(f"[{label}] {line}")
        if echo is not None:
            echo(lines[-1])

    cfg = Config.model_validate(payload["config"])
    out = {"label": label, "status": "ok", "log": lines}
    try:
        done = run_stages(
            cfg,
            payload["stages"],
            payload["folder"],
            registry,
            RunOptions(**payload["options"]),
            cache_root=payload["cache"],
            echo=emit,
        )
    except SoftnavError as exc:
        emit(f"failed: {exc}")
        summary = getattr(exc, "summary", None)  # a track that stopped safe: its log up to the stop
        if summary is not None and getattr(summary, "output", None) is not None:
            out.update(_track_stats(Path(summary.output)))
            return dict(out, status=f"stopped: {summary.status} at step {summary.steps}")
        return dict(out, status=f"failed: {exc}")
    out["stages"] = {k: v.status for k, v in done.items()}
    if "track" in done:
        out.update(_track_stats(done["track"].output))
    if "report" in done:
        out["columns"] = out.get("columns", {}) | report_columns(Path(done["report"].output) / "stats.json")
    return out


def report_columns(stats_path: Path) -> dict:
    """Extra table columns from a report's stats.json: the RMS and true RMS of each run of
    the path (``closed_loop_nominal``, ``open_loop_calibrated``, ...) and the calibration's
    held-out prediction RMS before and after, where the variant ran them."""
    from softnav.report.stats import RUN_KEYS

    doc = json.loads(stats_path.read_text())
    cols: dict = {}
    for key in (*RUN_KEYS, "open_loop"):
        if isinstance(doc.get(key), dict):
            cols[f"{key}_rms_mm"] = doc[key].get("error_rms_mm")
            cols[f"{key}_true_rms_mm"] = doc[key].get("true_error_rms_mm")
    cal = doc.get("calibration") or {}
    rms = cal.get("prediction_rms_mm") or {}
    for k in ("held_out_before", "held_out_after"):
        if k in rms:
            cols[f"calibration_{k}_mm"] = rms[k]
    # against the simulated robot's truth, where the probe carried it
    for k, v in (cal.get("registration_error") or {}).items():
        cols[f"calibration_{k}"] = abs(v)
    for name in ("shear_modulus_mpa", "initial_shear_modulus_mpa"):
        rel = (cal.get("parameters") or {}).get(name, {}).get("relative_error")
        if rel is not None:
            cols["calibration_shear_modulus_relative_error"] = rel
    return cols


def _track_stats(path: Path) -> dict:
    from softnav.io import schema
    from softnav.report.stats import error_stats, load_stats

    tr = schema.read_track(path).steps
    true = error_stats(tr["true_error_mm"], tr["time_s"])
    out = error_stats(tr["error_mm"], tr["time_s"]) | {k: true[k.removeprefix("true_")] for k in TRUE_STATS}
    if any(k in tr for k in schema.TRACK_LOAD_FIELDS):  # a run with loads: their columns too
        out["columns"] = load_stats(tr)
    return out


def _payloads(study_path: Path, force: bool) -> tuple[list[dict], StudyFile, Path]:
    study, base_path, results = load_study(study_path)
    cache = Path(study.cache).resolve()
    started = time.time()  # with --force, a shared entry rebuilt by another variant is not rebuilt again
    payloads = []
    for label, overrides, cfg in study_variants(study, base_path, study_path):
        payloads.append(
            {
                "label": label,
                "overrides": overrides,
                "config": cfg.model_dump(mode="json"),
                "stages": list(study.stages),
                "folder": str((results / label).resolve()),
                "cache": str(cache),
                "options": {"workers": 1, "force": force, "force_since": started if force else None},
            }
        )
    return payloads, study, results


def _execute(
    payloads: list[dict], workers: int | None, scheduler: str | None, registry, echo: Callable[[str], None]
) -> list[dict]:
    n = min(workers or os.cpu_count() or 1, len(payloads))
    in_process_only = registry is not None and not isinstance(registry, str)
    if scheduler is None and (n <= 1 or in_process_only):
        # one variant at a time: its stages get the machine's cores (a sweep's or a local
        # rom's solves); measured: the paper's local rom took 1507 s on one stage worker in
        # the online study, 360 s on 2 in a pipeline
        cores = max(1, os.cpu_count() or 1) if n <= 1 else 1
        for p in payloads:
            p["options"] = dict(p["options"], workers=cores)
        return [_serial(p, registry, echo) for p in payloads]
    if scheduler is not None:
        distributed = require("dask.distributed", "cluster", "the Dask scheduler (--scheduler)")
        Client, dask_completed = distributed.Client, distributed.as_completed

        with Client(scheduler) as client:
            futures = [
                client.submit(run_variant, p, registry, pure=False, key=f"softnav-{p['label']}") for p in payloads
            ]
            results = []
            for fut in dask_completed(futures):
                results.append(_collect(fut, echo))
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool:
            labels = {pool.submit(run_variant, p, registry): p["label"] for p in payloads}
            results = [_collect(f, echo, labels[f]) for f in as_completed(labels)]
    order = {p["label"]: i for i, p in enumerate(payloads)}
    return sorted(results, key=lambda r: order[r["label"]])


def _serial(payload: dict, registry, echo) -> dict:
    try:
        return run_variant(payload, registry, echo)
    except Exception as exc:  # as in the parallel executors: one crashed variant, the others go on
        log.debug("variant %s crashed", payload["label"], exc_info=True)
        echo(f"[{payload['label']}] failed: {type(exc).__name__}: {exc}")
        return {"label": payload["label"], "status": f"failed: {type(exc).__name__}: {exc}"}


def _collect(future, echo, label: str | None = None) -> dict:
    try:
        res = future.result()
    except Exception as exc:  # a crashed variant must not stop the others; reported in the table
        label = label or str(getattr(future, "key", "?")).removeprefix("softnav-")
        echo(f"[{label}] failed: {type(exc).__name__}: {exc}")
        return {"label": label, "status": f"failed: {type(exc).__name__}: {exc}"}
    for line in res.get("log", []):
        echo(line)
    return res


def study_table(payloads: list[dict], results: list[dict]) -> list[dict]:
    """One row per variant: label, each varied value, status, the statistics."""
    rows = []
    for p, r in zip(payloads, results):
        scalars = {k: v for k, v in p["overrides"].items() if not isinstance(v, (dict, list))}
        row = {"variant": p["label"], **scalars, "status": r["status"]}
        row.update({k: r.get(k) for k in TABLE_STATS + TRUE_STATS})
        rows.append(row)
    # the report's columns, in the order first met, blank for a variant without them
    extra = list(dict.fromkeys(k for r in results for k in r.get("columns", {})))
    for row, r in zip(rows, results):
        row.update({k: r.get("columns", {}).get(k) for k in extra})
    return rows


def table_csv(rows: list[dict]) -> str:
    """The study's rows as CSV text, one column per key of the first row."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def table_markdown(rows: list[dict], title: str) -> str:
    """The study's rows as a markdown table under the heading ``Study <title>`` (floats to 3 decimals)."""
    cols = list(rows[0])
    fmt = lambda v: "" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))
    lines = [f"# Study {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_study(
    path: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    registry: Mapping[str, Stage] | str | None = None,
    echo: Callable[[str], None] = log.info,
) -> tuple[list[dict], Path]:
    """Run every variant; write study.csv, study.md, study.json and study.png/.pdf into the
    study's results folder. Returns (table rows, results folder). A registry object runs the
    variants in this process; ``"module:attribute"`` names one that worker processes import."""
    path = Path(path)
    payloads, study, results = _payloads(path, force)
    echo(f"study {study.name}: {len(payloads)} variants, stages {', '.join(study.stages)}")
    outcomes = _execute(payloads, workers, scheduler, registry, echo)
    rows = study_table(payloads, outcomes)
    results.mkdir(parents=True, exist_ok=True)
    _write(results / "study.csv", table_csv(rows))
    _write(results / "study.md", table_markdown(rows, study.name))
    _write(results / "study.json", json.dumps(rows, indent=2) + "\n")
    ok = [r for r in rows if r["status"] == "ok" and r.get(TABLE_STATS[0]) is not None]
    if ok and all(k in ok[0] for k in study.vary):  # a plot over the varied values, when they are numbers or names
        from softnav.report.figures import save_figure, study_plot

        save_figure(study_plot(ok, list(study.vary), list(TABLE_STATS), study.name), results, "study")
    return rows, results
