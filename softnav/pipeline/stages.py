"""The real stage registry: adapters from the runner's ``func(cfg, inputs, output, options)``
to the stage modules in softnav.stages (imported lazily: the FEM loads only when needed)."""

from __future__ import annotations

import importlib
from pathlib import Path

from softnav.config import Config
from softnav.errors import SoftnavError
from softnav.pipeline.runner import RunOptions, StageSpec


def _stage(module: str):
    try:
        return importlib.import_module(f"softnav.stages.{module}")
    except ModuleNotFoundError as exc:
        if exc.name == f"softnav.stages.{module}":
            raise SoftnavError(f"stage module softnav.stages.{module} is not available in this build") from None
        raise


def _mesh(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    return _stage("mesh_stage").run(cfg, output)


def _sweep(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    return _stage("sweep_stage").run(cfg, output, workers=opt.workers, scheduler=opt.scheduler,
                                     resume=not opt.fresh, progress=opt.progress,
                                     on_mismatch="restart")


def _lookup(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    return _stage("lookup_stage").run(cfg, inputs["sweep"], output)


def _truth(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    from softnav.plant.fem_plant import plant_config

    return _stage("sweep_stage").run(plant_config(cfg), output, workers=opt.workers, scheduler=opt.scheduler,
                                     resume=not opt.fresh, progress=opt.progress,
                                     on_mismatch="restart")


def _truth_key(cfg: Config) -> dict:
    return {"plant_config": _stage("track_stage").truth_key(cfg)}


def _track(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    return _stage("track_stage").run(cfg, inputs["lookup"], output, truth_path=inputs["truth"],
                                     progress=opt.progress)


def _report(cfg: Config, inputs: dict, output: Path, opt: RunOptions) -> dict:
    return _stage("report_stage").run(cfg, inputs["sweep"], inputs["track"], output)


def _cavity_file(cfg: Config) -> dict:
    return {"cavity.mesh_file": cfg.cavity.mesh_file} if cfg.cavity.shape == "mesh" and cfg.cavity.mesh_file else {}


def _track_files(cfg: Config) -> dict:
    files = _cavity_file(cfg)
    if cfg.trajectory.kind == "csv" and cfg.trajectory.csv_file:
        files["trajectory.csv_file"] = cfg.trajectory.csv_file
    return files


_CORE = ("robot", "solver", "sweep")
_TRACK = _CORE + ("cavity", "controller", "trajectory", "plant", "track")

#: stage name -> spec, in pipeline order
REGISTRY: dict[str, StageSpec] = {
    "mesh": StageSpec("mesh", "mesh", ("robot-mesh",), (), _mesh),
    "sweep": StageSpec("sweep", "sweep.h5", _CORE, (), _sweep),
    "lookup": StageSpec("lookup", "lookup.h5", _CORE + ("cavity",), ("sweep",), _lookup, _cavity_file),
    # the simulated robot's own FEM sweep (plant_config: scaled material, optional denser grid)
    "truth": StageSpec("truth", "truth_sweep.h5", (), (), _truth, extra=_truth_key, implicit=True),
    "track": StageSpec("track", "track.h5", _TRACK, ("lookup", "truth"), _track, _track_files),
    "report": StageSpec("report", "report", ("config",), ("sweep", "track"), _report),
}
