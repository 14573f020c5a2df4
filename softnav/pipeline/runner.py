"""Run stages with content-hash caching (DVC's stage contract).

Each stage's output (a file or folder) gets a sidecar ``<output>.stamp.json``::

    {"stage": "sweep", "key": "<sha256>", "sections": {"robot": "<sha256>", ...},
     "inputs": {"sweep": "<sha256 of sweep.h5>", ...}, "output_sha256": "<sha256>", ...}

``key`` is the sha256 of the stage name, its config sections' hashes and its input files'
hashes. A stage is skipped ("up to date") when its stamp's key equals the current key and
its output still hashes to ``output_sha256``. Downstream stages key on the *content* of
upstream outputs, so an upstream re-run that reproduces the same file does not cascade.

With ``cache_root`` (studies) outputs live in ``cache_root/<stage>/<key>/`` and the
variant folder gets a symbolic link to them: variants with equal keys share one result.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping

from softnav import __version__
from softnav.config import Config, section_hash
from softnav.errors import InputError, SoftnavError

log = logging.getLogger(__name__)

STAMP_SUFFIX = ".stamp.json"


@dataclass(frozen=True)
class RunOptions:
    """Runtime settings (CLI flags, not config)."""

    workers: int | None = None
    scheduler: str | None = None
    progress: bool = False
    force: bool = False
    force_since: float | None = None  # with force: outputs stamped after this time count as rebuilt (studies)
    fresh: bool = False  # set by the runner: the old output belongs to another key (no resume)


@dataclass(frozen=True)
class StageSpec:
    """One stage: its output name, the config sections and upstream outputs it depends on,
    and ``func(cfg, inputs: {stage: Path}, output: Path, options) -> dict``."""

    name: str
    output: str
    sections: tuple[str, ...]
    needs: tuple[str, ...]
    func: Callable[[Config, dict, Path, RunOptions], dict]
    files: Callable[[Config], dict] = field(default=lambda cfg: {})  # config-referenced input files
    extra: Callable[[Config], dict] = field(default=lambda cfg: {})  # further {name: hash} the key covers
    implicit: bool = False  # run whenever a listed stage needs it (not named in pipeline files)


# ----------------------------------------------------------------------------- hashing

def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, or of a folder's (relative name, file hash) list; hidden
    temporaries and stamps are left out."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path).as_posix()
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(path).parts) \
                    and not rel.endswith(STAMP_SUFFIX):
                h.update(rel.encode() + b"\0" + file_sha256(p).encode())
        return h.hexdigest()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def section_hashes(cfg: Config, names) -> dict:
    """{dotted section name: sha256}; ``robot-mesh`` is the robot without material and u_max
    (what the mesh is built from), ``config`` the whole config."""
    out = {}
    for name in names:
        if name == "config":
            out[name] = section_hash(cfg)
        elif name == "robot-mesh":
            out[name] = section_hash(cfg.robot.model_copy(update={"material": None, "u_max_kpa": 0.0}))
        else:
            out[name] = section_hash(getattr(cfg, name))
    return out


def stage_key(stage: str, sections: dict, inputs: dict) -> str:
    blob = json.dumps({"stage": stage, "sections": sections, "inputs": inputs}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def stamp_path(output: Path) -> Path:
    return output.with_name(output.name + STAMP_SUFFIX)


def read_stamp(output: Path) -> dict | None:
    try:
        return json.loads(stamp_path(output).read_text())
    except (OSError, ValueError):
        return None


def write_stamp(output: Path, stamp: dict) -> None:
    path = stamp_path(output)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(stamp, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def up_to_date(output: Path, key: str) -> bool:
    st = read_stamp(output)
    return bool(st and st.get("key") == key and output.exists() and file_sha256(output) == st.get("output_sha256"))


# ----------------------------------------------------------------------------- cache lock

@contextmanager
def cache_lock(folder: Path, poll_s: float = 0.5, on_wait: Callable[[str], None] | None = None):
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

@dataclass
class StageResult:
    stage: str
    status: str  # "ran" | "skipped"
    output: Path
    key: str
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def _inputs(spec: StageSpec, outputs: dict, results: Path, registry: Mapping[str, StageSpec]) -> dict:
    paths = {}
    for need in spec.needs:
        if need in outputs:
            paths[need] = outputs[need]
            continue
        p = results / registry[need].output
        if not p.exists():
            raise InputError(f"stage {spec.name} needs {p} (output of stage {need}, which is not in this pipeline)")
        paths[need] = p
    return paths


def _input_hashes(spec: StageSpec, cfg: Config, paths: dict) -> dict:
    hashes = {need: file_sha256(p) for need, p in paths.items()}
    for label, p in spec.files(cfg).items():
        p = Path(p)
        if not p.is_file():
            raise InputError(f"{p}: no such file (config {label}, needed by stage {spec.name})")
        hashes[label] = file_sha256(p)
    return hashes


def _skip(output: Path, key: str, options: RunOptions) -> bool:
    if not options.force:
        return up_to_date(output, key)
    if options.force_since is None:
        return False
    try:
        rebuilt = stamp_path(output).stat().st_mtime >= options.force_since
    except OSError:
        return False
    return rebuilt and up_to_date(output, key)


def run_stage(spec: StageSpec, cfg: Config, paths: dict, output: Path, key: str, stamp: dict,
              options: RunOptions, echo: Callable[[str], None]) -> StageResult:
    """Run one stage unless up to date; writes the stamp after a successful run."""
    if _skip(output, key, options):
        echo(f"{spec.name}: up to date (skipped)")
        return StageResult(spec.name, "skipped", output, key)
    old = read_stamp(output)
    fresh = options.force or bool(old and old.get("key") != key)
    echo(f"{spec.name}: running -> {output}")
    output.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    info = spec.func(cfg, paths, output, replace(options, fresh=fresh)) or {}
    dt = time.perf_counter() - t0
    if not output.exists():
        raise SoftnavError(f"stage {spec.name} finished without writing {output}")
    write_stamp(output, dict(stamp, output_sha256=file_sha256(output), seconds=round(dt, 3),
                             softnav_version=__version__))
    echo(f"{spec.name}: done in {dt:.1f} s")
    return StageResult(spec.name, "ran", output, key, dt, info if isinstance(info, dict) else {})


def _with_implicit(stages: list, registry: Mapping[str, StageSpec]) -> list:
    """``stages`` plus the implicit stages they need, in registry order."""
    want = set(stages)
    for name in reversed(list(registry)):
        if name in want:
            want.update(n for n in registry[name].needs if registry[n].implicit)
    return [s for s in registry if s in want]


def run_stages(cfg: Config, stages, results: str | Path, registry: Mapping[str, StageSpec],
               options: RunOptions = RunOptions(), cache_root: str | Path | None = None,
               echo: Callable[[str], None] = log.info) -> dict[str, StageResult]:
    """Run ``stages`` (in registry order) for ``cfg`` into ``results``; returns per-stage results.

    Without ``cache_root`` each output is written in ``results``; with it, in
    ``cache_root/<stage>/<key>/`` (shared, locked) with a link from ``results``.
    """
    results = Path(results)
    results.mkdir(parents=True, exist_ok=True)
    if cache_root is None:  # one run at a time per results folder
        with cache_lock(results, on_wait=echo):
            return _run_all(cfg, stages, results, registry, options, None, echo)
    return _run_all(cfg, stages, results, registry, options, Path(cache_root), echo)


def _run_all(cfg, stages, results: Path, registry, options, cache_root: Path | None, echo) -> dict:
    unknown = [s for s in stages if s not in registry]
    if unknown:
        raise InputError(f"unknown stage {unknown[0]!r} (known: {', '.join(registry)})")
    order = _with_implicit(list(stages), registry)
    outputs: dict[str, Path] = {}
    done: dict[str, StageResult] = {}
    for name in order:
        spec = registry[name]
        paths = _inputs(spec, outputs, results, registry)
        sections = dict(section_hashes(cfg, spec.sections), **spec.extra(cfg))
        inputs = _input_hashes(spec, cfg, paths)
        key = stage_key(name, sections, inputs)
        stamp = {"stage": name, "key": key, "sections": sections, "inputs": inputs}
        if cache_root is None:
            res = run_stage(spec, cfg, paths, results / spec.output, key, stamp, options, echo)
        else:
            entry = cache_root / name / key
            with cache_lock(entry, on_wait=echo):
                res = run_stage(spec, cfg, paths, entry / spec.output, key, stamp, options, echo)
            _link(entry / spec.output, results / spec.output)
        outputs[name] = res.output
        done[name] = res
    return done
