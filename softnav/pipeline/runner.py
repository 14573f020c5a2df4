"""``softnav run PIPELINE.yaml`` and the studies: stages chained with content-hash caching.

The stages and their declarations come from :mod:`softnav.stages` (``STAGES``, the only
list); each run goes through :func:`softnav.stages.cache.run_cached`, which writes a stamp
beside each output (the key: the stage's config sections' and input files' hashes).

With ``cache_root`` (studies) outputs live in ``cache_root/<stage>/<key>/`` and the
variant folder gets a symbolic link to them: variants with equal keys share one result.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softnav.config import Config, load_config
from softnav.errors import InputError
from softnav.stages.base import RunContext, Stage
from softnav.stages.cache import StageResult, run_cached, stage_key, stamp_path, up_to_date

log = logging.getLogger(__name__)

__all__ = [
    "RunOptions",
    "StageResult",
    "cache_lock",
    "check_against",
    "load_pipeline_config",
    "pipeline_status",
    "read_reference",
    "run_pipeline",
    "run_stages",
]


@dataclass(frozen=True)
class RunOptions:
    """Runtime settings of a pipeline run (CLI flags, not config)."""

    workers: int | None = None
    scheduler: str | None = None
    progress: bool = False
    force: bool = False
    force_since: float | None = None  # with force: outputs stamped after this time count as rebuilt (studies)
    config_path: Path | None = None  # the pipeline's config file (None: a study's variant)
    #: {stage: {option: typed value}}: a pipeline file's ``options`` (Stage.parse_options)
    stage_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def context(self, base_dir: Path | None = None) -> RunContext:
        """The stages' run context for these options (resume unless forced)."""
        return RunContext(
            workers=self.workers,
            scheduler=self.scheduler,
            progress=self.progress,
            resume=not self.force,
            replace_stale=True,
            base_dir=base_dir,
            config_path=self.config_path,
        )


def default_registry() -> Mapping[str, Stage]:
    from softnav.stages import STAGES

    return STAGES


# ----------------------------------------------------------------------------- cache lock


@contextmanager
def cache_lock(folder: Path, poll_s: float = 0.5, on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
    """Exclusive lock on a cache entry across processes (and hosts sharing the folder): a
    ``.lock`` file created with O_EXCL; a lock left by a dead process on this host is taken over."""
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".lock"
    me = f"{socket.gethostname()} {os.getpid()}"
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _stale(lock):
                lock.unlink(missing_ok=True)
                continue
            if on_wait is not None:
                on_wait(f"waiting for {lock} (held by {_holder(lock)})")
                on_wait = None
            time.sleep(poll_s)
            continue
        os.write(fd, me.encode())
        os.close(fd)
        break
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _holder(lock: Path) -> str:
    try:
        return lock.read_text().strip() or "?"
    except OSError:
        return "?"


def _stale(lock: Path) -> bool:
    try:
        host, pid = lock.read_text().split()
    except (OSError, ValueError):
        return False
    if host != socket.gethostname():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _link(target: Path, link: Path) -> None:
    """Point ``link`` (in a variant folder) at a cache entry, replacing what was there."""
    link.parent.mkdir(parents=True, exist_ok=True)
    tmp = link.with_name(f".{link.name}.link-{os.getpid()}")
    tmp.unlink(missing_ok=True)
    os.symlink(os.path.relpath(target, link.parent), tmp)
    if link.is_dir() and not link.is_symlink():
        shutil.rmtree(link)
    os.replace(tmp, link)


# ----------------------------------------------------------------------------- the runner


def _skipper(options: RunOptions) -> Callable[[Path, str], bool]:
    def skip(output: Path, key: str) -> bool:
        if not options.force:
            return up_to_date(output, key)
        if options.force_since is None:
            return False
        try:
            rebuilt = stamp_path(output).stat().st_mtime >= options.force_since
        except OSError:
            return False
        return rebuilt and up_to_date(output, key)

    return skip


def _inputs(stage: Stage, cfg: Config, outputs: dict, results: Path, registry: Mapping[str, Stage]) -> dict:
    paths = {}
    for name in stage.inputs_for(cfg):
        if name in outputs:
            paths[name] = outputs[name]
            continue
        p = results / registry[name].output
        if not p.exists():
            raise InputError(f"stage {stage.name} needs {p} (output of stage {name}, which is not in this pipeline)")
        paths[name] = p
    # optional inputs come from this run only: a stale file of another pipeline is never read
    paths.update({name: outputs[name] for name in stage.optional_inputs if name in outputs})
    return paths


def _with_implicit(stages: list, registry: Mapping[str, Stage], cfg: Config) -> list:
    """``stages`` plus the implicit stages they need for ``cfg``, in registry order."""
    want = set(stages)
    for name in reversed(list(registry)):
        if name in want:
            want.update(n for n in registry[name].inputs_for(cfg) if registry[n].implicit)
    return [s for s in registry if s in want]


def run_stages(
    cfg: Config,
    stages,
    results: str | Path,
    registry: Mapping[str, Stage] | None = None,
    options: RunOptions = RunOptions(),
    cache_root: str | Path | None = None,
    echo: Callable[[str], None] = log.info,
) -> dict[str, StageResult]:
    """Run ``stages`` (in registry order) for ``cfg`` into ``results``; returns per-stage results.

    Without ``cache_root`` each output is written in ``results``; with it, in
    ``cache_root/<stage>/<key>/`` (shared, locked) with a link from ``results``.
    """
    from softnav.io.files import check_output

    registry = default_registry() if registry is None else registry
    results = check_output(results, folder=True, option="results")
    if cache_root is not None:
        check_output(cache_root, folder=True, option="cache")
    results.mkdir(parents=True, exist_ok=True)
    if cache_root is None:  # one run at a time per results folder
        with cache_lock(results, on_wait=echo):
            return _run_all(cfg, stages, results, registry, options, None, echo)
    return _run_all(cfg, stages, results, registry, options, Path(cache_root), echo)


def _run_all(
    cfg: Config,
    stages,
    results: Path,
    registry: Mapping[str, Stage],
    options: RunOptions,
    cache_root: Path | None,
    echo: Callable[[str], None],
) -> dict[str, StageResult]:
    unknown = [s for s in stages if s not in registry]
    if unknown:
        raise InputError(f"unknown stage {unknown[0]!r} (known: {', '.join(registry)})")
    ctx = options.context()
    skip = _skipper(options)
    base = cfg
    outputs: dict[str, Path] = {}
    done: dict[str, StageResult] = {}
    for name in _with_implicit(list(stages), registry, cfg):
        stage = registry[name]
        paths = _inputs(stage, cfg, outputs, results, registry)
        sctx = stage.with_options(ctx, options.stage_options.get(name, {}))
        if cache_root is None:
            res = run_cached(stage, cfg, paths, results / stage.output, sctx, skip, echo)
        else:
            entry = cache_root / name / stage_key(stage, cfg, paths, ctx=sctx).key
            with cache_lock(entry, on_wait=echo):
                res = run_cached(stage, cfg, paths, entry / stage.output, sctx, skip, echo)
            _link(entry / stage.output, results / stage.output)
        outputs[name] = res.output
        done[name] = res
        if stage.config_output is not None:
            cfg = _overlaid(base, Path(res.output) / stage.config_output)
            echo(f"{name}: the later stages use the config overlaid with {Path(res.output) / stage.config_output}")
    return done


def _overlaid(base: Config, path: Path) -> Config:
    """The effective config of the stages after a ``config_output`` stage (calibrate): the
    pipeline's config ``base`` overlaid with the values the stage fitted (its overlay file at
    ``path``). Their keys hash this config's sections, so a change to any section of the
    pipeline's config, and a new fit, both reach every stage that reads it."""
    from softnav.config import overlay_config, read_overlay

    return overlay_config(base, read_overlay(path))


def pipeline_status(  # noqa: PLR0912 - one branch per reason a stage would run
    cfg: Config,
    stages,
    results: str | Path,
    registry: Mapping[str, Stage] | None = None,
    stage_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[tuple[str, str, str]]:
    """``(stage, state, why)`` for each stage a run of ``stages`` would go through, in
    order, without running anything (``softnav run --status``, as ``dvc status``).

    ``state`` is ``"up to date"``, ``"would run"`` (its own key or output changed: ``why``
    names the version, config sections or inputs), or ``"may run"``: its own key is current
    but an upstream stage would run, and the cache keys on the upstream's *content*, which
    only the run can tell (after a ``config_output`` stage that would run, the effective
    config of the later stages is not known yet either)."""
    from softnav.stages.cache import why_stale

    registry = default_registry() if registry is None else registry
    results = Path(results)
    unknown = [s for s in stages if s not in registry]
    if unknown:
        raise InputError(f"unknown stage {unknown[0]!r} (known: {', '.join(registry)})")
    base = cfg
    rows: list[tuple[str, str, str]] = []
    pending: list[str] = []
    waiting_for: str | None = None
    for name in _with_implicit(list(stages), registry, cfg):
        stage = registry[name]
        if waiting_for is not None:
            rows.append((name, "may run", f"its config is the pipeline's overlaid with {waiting_for}'s new fit"))
            pending.append(name)
            continue
        names = [*stage.inputs_for(cfg), *(n for n in stage.optional_inputs if n in {r[0] for r in rows})]
        paths = {n: results / registry[n].output for n in names}
        ups = [n for n in names if n in pending]
        missing = [n for n, p in paths.items() if not p.exists()]
        if missing and set(missing) <= set(ups):
            state, why = "may run", f"after {', '.join(ups)}"
        elif missing:
            state, why = "would run", f"no output of {', '.join(missing)} (not in this pipeline)"
        else:
            try:
                sctx = stage.with_options(RunContext(), (stage_options or {}).get(name, {}))
                stale = why_stale(results / stage.output, stage_key(stage, cfg, paths, ctx=sctx))
            except InputError as exc:
                stale = str(exc)
            if stale is not None:
                state, why = "would run", stale
            elif ups:
                state, why = "may run", f"after {', '.join(ups)}"
            else:
                state, why = "up to date", "stamp matches"
        rows.append((name, state, why))
        if state != "up to date":
            pending.append(name)
        if stage.config_output is not None:
            if state == "up to date":
                cfg = _overlaid(base, results / stage.output / stage.config_output)
            else:
                waiting_for = name
    return rows


def load_pipeline_config(config_path: Path) -> Config:
    """The config with its file references made absolute (stages may run from any folder)."""
    from softnav.config import absolutise_files

    cfg = load_config(config_path)
    return Config.model_validate(absolutise_files(cfg.model_dump(mode="json"), config_path.parent))


def run_pipeline(
    path: str | Path,
    force: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    registry: Mapping[str, Stage] | None = None,
    results: str | Path | None = None,
    progress: bool = False,
    echo: Callable[[str], None] = log.info,
) -> dict[str, StageResult]:
    """Run the pipeline file at ``path``; ``registry`` defaults to the real stages."""
    from softnav.pipeline.model import load_pipeline

    pipe, config_path, default_results = load_pipeline(path)
    cfg = load_pipeline_config(config_path)
    options = RunOptions(
        workers=workers or pipe.workers,
        scheduler=scheduler,
        progress=progress,
        force=force,
        config_path=Path(config_path),
        stage_options=pipe.options,
    )
    out = Path(results) if results is not None else default_results
    return run_stages(cfg, pipe.stages, out, registry, options, echo=echo)


def read_reference(path: str | Path) -> dict:
    """A committed stats.json to check a run against; errors name the file."""
    import json

    from softnav.errors import InputError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read reference statistics ({exc.strerror})") from None
    except ValueError as exc:
        raise InputError(f"{path}: not a JSON file ({exc})") from None


def check_against(done: dict[str, StageResult], reference: dict) -> list[str]:
    """Compare the report's stats.json of a finished run with ``reference`` (see
    softnav.report.stats.REFERENCE_TOLERANCES); returns the failures, one line each."""
    import json

    from softnav.errors import InputError
    from softnav.report.stats import compare_stats

    if "report" not in done:
        raise InputError("--check needs the report stage in the pipeline")
    ours = json.loads((done["report"].output / "stats.json").read_text())
    return compare_stats(ours, reference)
