"""Content-hash caching of one stage run (DVC's stage contract).

Each output (a file or folder) gets a sidecar ``<output>.stamp.json``::

    {"stage": "sweep", "key": "<sha256>", "sections": {"robot": "<sha256>", ...},
     "inputs": {"sweep": "<sha256 of sweep.h5>", ...}, "output_sha256": "<sha256>", ...}

``key`` is the hash of the stage name, its config sections' hashes, its input files'
hashes (softnav.hashing) and the versions of the code and of the file schema
(``softnav.__version__``, :data:`softnav.io.schema.SCHEMA_VERSION`; both move with every
change that changes a result, see CHANGELOG.md). A stage is skipped ("up to date") when
its stamp's key equals the current key and its output still hashes to ``output_sha256``.
Downstream stages key on the *content* of upstream outputs, so an upstream re-run that
reproduces the same file does not cascade. :func:`run_cached` is used by ``softnav run``
for every stage and by ``softnav track`` / ``pump-sim`` for the truth sweep: one cache,
one key.

A stamp is a promise that the output is the complete result of its key, so it is written
only when the stage's typed summary says so (:func:`completed`), and the stamp at an
output is removed *before* its stage starts: an interrupted (Ctrl-C), failed or partial
run leaves its old output unstamped, and the next run re-runs it instead of calling it
current. :func:`why_stale` says why a stage would run (``softnav run --status``).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from softnav import __version__
from softnav.config import Config
from softnav.errors import InputError, Interrupted, SoftnavError, StageIncomplete
from softnav.hashing import STAMP_SUFFIX, content_hash, file_hash
from softnav.io.schema import SCHEMA_VERSION
from softnav.stages.base import RunContext, Stage, Summary

log = logging.getLogger(__name__)

__all__ = [
    "VERSIONS",
    "StageKey",
    "StageResult",
    "completed",
    "invalidate",
    "read_stamp",
    "run_cached",
    "stage_key",
    "stamp_path",
    "up_to_date",
    "why_stale",
]

#: what the code and the file schema are: part of every key, so a release that changes a
#: result re-runs every stage it touches
VERSIONS: dict[str, str] = {"softnav": __version__, "schema": str(SCHEMA_VERSION)}


@dataclass(frozen=True)
class StageKey:
    """What a stage run depends on: its config sections' and input files' hashes, and the
    code's and the schema's versions."""

    stage: str
    sections: dict[str, str]
    inputs: dict[str, str]
    versions: dict[str, str] = field(default_factory=lambda: dict(VERSIONS))

    @property
    def key(self) -> str:
        """The one hash of the stage name, sections, inputs and versions: a stamp's ``key``."""
        return content_hash(
            {"stage": self.stage, "sections": self.sections, "inputs": self.inputs, "versions": self.versions}
        )

    def stamp(self) -> dict:
        """The stamp of this key; :func:`run_cached` adds ``output_sha256`` and ``seconds``."""
        return {
            "stage": self.stage,
            "key": self.key,
            "sections": self.sections,
            "inputs": self.inputs,
            "versions": self.versions,
        }


@dataclass
class StageResult:
    """A stage run (or skip) of a pipeline."""

    stage: str
    status: str  # "ran" | "skipped"
    output: Path
    key: str
    seconds: float = 0.0
    summary: Summary | None = None
    fresh: bool = field(default=False)


def stage_key(
    stage: Stage, cfg: Config, inputs: Mapping[str, Path], base_dir: Path | None = None, ctx: RunContext | None = None
) -> StageKey:
    """The key of running ``stage`` on ``cfg`` with ``inputs`` (and the stage's options in
    ``ctx``, where they differ from the defaults); missing files are an InputError."""
    hashes = {}
    for name, p in inputs.items():
        if not Path(p).exists():
            raise InputError(f"stage {stage.name} needs {p} (output of stage {name})")
        hashes[name] = file_hash(p)
    for label, p in stage.files(cfg, base_dir).items():
        if not Path(p).is_file():
            raise InputError(f"{p}: no such file (config {label}, needed by stage {stage.name})")
        hashes[label] = file_hash(p)
    options = stage.options_key(ctx) if ctx is not None else {}
    return StageKey(stage.name, stage.key_sections(cfg) | options, hashes)


def stamp_path(output: Path) -> Path:
    """The stamp beside ``output``: ``<output>.stamp.json``."""
    return output.with_name(output.name + STAMP_SUFFIX)


def read_stamp(output: Path) -> dict | None:
    """The stamp at ``output``, or None when there is none or it is no JSON."""
    try:
        return json.loads(stamp_path(output).read_text())
    except (OSError, ValueError):
        return None


def write_stamp(output: Path, stamp: dict) -> None:
    path = stamp_path(output)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps(stamp, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def invalidate(output: Path) -> None:
    """Remove the stamp at ``output``: what lies there is no longer taken for any key."""
    stamp_path(output).unlink(missing_ok=True)


def up_to_date(output: Path, key: str) -> bool:
    """True when the stamp at ``output`` has ``key`` and the output still hashes to the
    stamp's ``output_sha256`` (the default ``skip`` of :func:`run_cached`)."""
    st = read_stamp(output)
    return bool(st and st.get("key") == key and output.exists() and file_hash(output) == st.get("output_sha256"))


def completed(summary: Summary) -> bool:
    """True when ``summary`` says its stage did all of its work: its ``status`` (where it
    has one) is ``"completed"`` and it is not :attr:`~softnav.stages.base.Summary.failed`."""
    return getattr(summary, "status", "completed") == "completed" and not summary.failed


def why_stale(output: Path, key: StageKey) -> str | None:
    """Why the stage of ``key`` would run into ``output`` (None: it is up to date): the
    missing output or stamp, the changed versions, config sections, inputs, or an output
    changed since it was stamped."""
    if not output.exists():
        return "no output"
    st = read_stamp(output)
    if st is None:
        return "no stamp (never completed here, or its last run was interrupted, failed or partial)"
    if st.get("key") == key.key:
        return None if file_hash(output) == st.get("output_sha256") else "output changed since it was stamped"
    reasons = []
    old_versions = st.get("versions") or {"softnav": st.get("softnav_version", "?"), "schema": "?"}
    for name, now in key.versions.items():
        if old_versions.get(name) != now:
            reasons.append(f"{name} version {old_versions.get(name, '?')} -> {now}")
    for label, what in (("config", "sections"), ("input", "inputs")):
        old, new = st.get(what) or {}, getattr(key, what)
        changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        if changed:
            reasons.append(f"{label} {', '.join(changed)} changed")
    return "; ".join(reasons) or "key changed"


def run_cached(
    stage: Stage,
    cfg: Config,
    inputs: Mapping[str, Path],
    output: Path,
    ctx: RunContext,
    skip: Callable[[Path, str], bool] = up_to_date,
    echo: Callable[[str], None] = log.info,
) -> StageResult:
    """Run ``stage`` into ``output`` unless ``skip(output, key)``; stamps a completed run.

    An old output of another key is stale: the stage starts over (``replace_stale``)
    instead of refusing it. The stamp at ``output`` is removed before the stage starts, and
    a run that does not complete is never stamped: Ctrl-C (a ``KeyboardInterrupt``, or a
    summary of status ``interrupted``) raises :class:`~softnav.errors.Interrupted` (exit
    130), any other incomplete summary :class:`~softnav.errors.StageIncomplete` (exit 1),
    after the stage has kept its partial output."""
    key = stage_key(stage, cfg, inputs, ctx.base_dir, ctx)
    if skip(output, key.key):
        echo(f"{stage.name}: up to date (skipped)")
        return StageResult(stage.name, "skipped", output, key.key)
    old = read_stamp(output)
    fresh = bool(old and old.get("key") != key.key) or not ctx.resume
    invalidate(output)
    echo(f"{stage.name}: running -> {output}")
    output.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        summary = stage.run(cfg, inputs, output, replace(ctx, replace_stale=True, resume=ctx.resume and not fresh))
    except KeyboardInterrupt:
        raise Interrupted(f"{stage.name}: interrupted; {output} is not cached (the next run re-runs it)") from None
    dt = time.perf_counter() - t0
    if not completed(summary):
        kind = Interrupted if getattr(summary, "status", "") == "interrupted" else StageIncomplete
        raise kind(f"{stage.name} did not complete ({summary.line()}); not cached: the next run re-runs it")
    if not output.exists():
        raise SoftnavError(f"stage {stage.name} finished without writing {output}")
    write_stamp(output, dict(key.stamp(), output_sha256=file_hash(output), seconds=round(dt, 3)))
    echo(f"{stage.name}: done in {dt:.1f} s")
    return StageResult(stage.name, "ran", output, key.key, dt, summary, fresh)
