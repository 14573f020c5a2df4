"""Pipeline and study files: typed models (extra keys refused), loaders, config overrides.

A pipeline file::

    name: ci
    config: ../configs/ci.yaml     # relative to the pipeline file
    stages: [mesh, sweep, lookup, track, report]
    results: results/ci            # relative to the working directory
    workers: 2                     # optional: sweep worker processes
    options: {view: {fps: 10}}     # optional: a stage's options (its Options, checked strictly)

A study file::

    name: samples_vs_error
    base: ../ci.yaml               # relative to the study file
    mode: grid                     # grid (all combinations) | list (i-th values together)
    vary: {sweep.points_per_axis: [5, 9], controller.jacobian: [fitted, analytic]}
    fixed: {plant.points_per_axis: 17}   # optional: overrides shared by every variant
    stages: [sweep, lookup, track]
    results: results/studies/samples_vs_error
    cache: results/cache           # content-addressed stage outputs shared by variants
"""

from __future__ import annotations

import copy
import itertools
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictStr,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from softnav.config import PROBLEM_SEP, Config, absolutise_files, format_errors, join_items, read_yaml
from softnav.errors import ConfigError
from softnav.stages import PIPELINE_STAGES as STAGE_ORDER  # the one list of stages
from softnav.stages import STAGES


def _known_stage(name: str) -> str:
    if name not in STAGE_ORDER:
        raise ValueError(f"unknown stage {name!r} (known: {', '.join(STAGE_ORDER)})")
    return name


StageName = Annotated[StrictStr, AfterValidator(_known_stage)]


class _File(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @field_validator("stages", check_fields=False)
    @classmethod
    def _order(cls, v):
        if len(set(v)) != len(v):
            dup = next(s for s in v if v.count(s) > 1)
            raise ValueError(f"stage {dup!r} listed twice")
        return tuple(sorted(v, key=STAGE_ORDER.index))


class PipelineFile(_File):
    """A pipeline file: the config it runs, the stages in order, the results folder and workers."""

    name: StrictStr
    config: StrictStr
    stages: Annotated[tuple[StageName, ...], Field(min_length=1)] = STAGE_ORDER
    results: StrictStr | None = None
    workers: Annotated[int, Strict(), Field(gt=0)] | None = None
    #: {stage: {option: value}}: the stage's ``Options`` (softnav.stages.base.Stage.parse_options)
    options: dict[StageName, dict[StrictStr, Any]] = {}

    @field_validator("options")
    @classmethod
    def _stage_options(cls, v: dict[str, dict[str, Any]], info: ValidationInfo) -> dict[str, dict[str, Any]]:
        out = {}
        for name, values in v.items():
            if name not in info.data.get("stages", STAGE_ORDER):
                raise ValueError(f"{name}: options of a stage the pipeline does not run")
            try:
                out[name] = STAGES[name].parse_options(values)
            except ValueError as exc:
                raise ValueError(f"{name}.{exc}") from None
        return out


class StudyFile(_File):
    """A study file: a base pipeline, the config keys to vary (a grid or a list of variants),
    the keys held fixed, the stages to run per variant and the shared cache."""

    name: StrictStr
    base: StrictStr
    vary: Annotated[dict[str, Annotated[list[Any], Field(min_length=1)]], Field(min_length=1)]
    fixed: dict[str, Any] = {}
    mode: Literal["grid", "list"] = "grid"
    stages: Annotated[tuple[StageName, ...], Field(min_length=1)] = ("sweep", "lookup", "track", "report")
    results: StrictStr | None = None
    cache: StrictStr = "results/cache"
    #: list mode: one name per variant for its folder and table row (instead of the values,
    #: which may be whole sections)
    labels: tuple[StrictStr, ...] | None = None


def _load(model, path: Path):
    try:
        return model.model_validate(read_yaml(path))
    except ValidationError as err:
        raise ConfigError(format_errors(path, err)) from None


def _existing(path: Path, key: str, value: str) -> Path:
    target = (path.parent / value).resolve()
    if not target.is_file():
        raise ConfigError(f"{path}: {key} = {value!r}: no such file ({target})")
    return target


def load_pipeline(path: str | Path) -> tuple[PipelineFile, Path, Path]:
    """Returns (pipeline, config path, results folder); errors name the file and key."""
    path = Path(path)
    p = _load(PipelineFile, path)
    return p, _existing(path, "config", p.config), Path(p.results or f"results/{p.name}")


def load_study(path: str | Path) -> tuple[StudyFile, Path, Path]:
    """Returns (study, base config path, results folder)."""
    path = Path(path)
    s = _load(StudyFile, path)
    if s.mode == "list" and len({len(v) for v in s.vary.values()}) > 1:
        lens = {k: len(v) for k, v in s.vary.items()}
        raise ConfigError(f"{path}: vary: mode 'list' needs lists of equal length, got {lens}")
    if s.labels is not None:
        n = len(variant_values(s))
        if s.mode != "list" or len(s.labels) != n or len(set(s.labels)) != n:
            raise ConfigError(f"{path}: labels: needs mode 'list' and {n} distinct names, one per variant")
    return s, _existing(path, "base", s.base), Path(s.results or f"results/studies/{s.name}")


# ----------------------------------------------------------------------------- overrides


def variant_values(study: StudyFile) -> list[dict]:
    """The overrides of each variant, ``{dotted.key: value}``, in file order."""
    keys = list(study.vary)
    rows = itertools.product(*study.vary.values()) if study.mode == "grid" else zip(*study.vary.values())
    return [dict(zip(keys, row)) for row in rows]


def set_dotted(data: dict, key: str, value) -> dict:
    """A deep copy of ``data`` with ``data[a][b][c] = value`` for ``key = 'a.b.c'``
    (missing intermediate sections are created; the model then rejects unknown names)."""
    out = copy.deepcopy(data)
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"vary: {key}: {part!r} is a value, not a section")
        node = nxt
    node[parts[-1]] = value
    return out


def variant_label(index: int, overrides: dict) -> str:
    """A folder name: ``003_points_per_axis-17_jacobian-analytic`` (``{"variant": name}``:
    ``003_name``)."""
    parts = [v if k == "variant" else f"{k.rsplit('.', 1)[-1]}-{v}" for k, v in overrides.items()]
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", f"{index:03d}_" + "_".join(parts))


def make_variant(base: dict, overrides: dict, name: str, study_path: Path, fixed: dict | None = None) -> Config:
    """Validate the base config with ``fixed`` and ``overrides``; errors name the study file and key."""
    data = dict(base)
    overrides = {**(fixed or {}), **overrides}
    for key, value in overrides.items():
        data = set_dotted(data, key, value)
    data["name"] = name
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        items = []
        for e in err.errors():
            loc = ".".join(str(p) for p in e["loc"])
            key = next((k for k in overrides if loc == k or loc.startswith(k + ".") or k.startswith(loc)), loc)
            where = "fixed" if fixed and key in fixed else "vary"
            value = overrides.get(key, e.get("input"))
            for msg in e["msg"].removeprefix("Value error, ").split(PROBLEM_SEP):
                items.append(f"{where}.{key} = {value!r}: {msg} (at {loc})")
        raise ConfigError(join_items(study_path, items)) from None


def study_variants(study: StudyFile, base_path: Path, study_path: Path) -> list[tuple[str, dict, Config]]:
    """(label, overrides, config) of every variant, all validated before anything runs."""
    base = absolutise_files(read_yaml(base_path), base_path.parent)
    out = []
    for i, ov in enumerate(variant_values(study)):
        label = variant_label(i, ov if study.labels is None else {"variant": study.labels[i]})
        out.append((label, ov, make_variant(base, ov, f"{study.name}/{label}", study_path, study.fixed)))
    return out
