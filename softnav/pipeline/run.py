"""``softnav run PIPELINE.yaml``: one config through its stages, cached."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Mapping

from softnav.config import Config, load_config
from softnav.pipeline.model import absolutise_files, load_pipeline
from softnav.pipeline.runner import RunOptions, StageResult, StageSpec, run_stages

log = logging.getLogger(__name__)


def load_pipeline_config(config_path: Path) -> Config:
    """The config with its file references made absolute (stages may run from any folder)."""
    cfg = load_config(config_path)
    data = absolutise_files(cfg.model_dump(mode="json"), config_path.parent)
    return Config.model_validate(data)


def run_pipeline(path: str | Path, force: bool = False, scheduler: str | None = None,
                 workers: int | None = None, registry: Mapping[str, StageSpec] | None = None,
                 results: str | Path | None = None, progress: bool = False,
                 echo: Callable[[str], None] = log.info) -> dict[str, StageResult]:
    """Run the pipeline file at ``path``; ``registry`` defaults to the real stages."""
    if registry is None:
        from softnav.pipeline.stages import REGISTRY as registry
    pipe, config_path, default_results = load_pipeline(path)
    cfg = load_pipeline_config(config_path)
    options = RunOptions(workers=workers or pipe.workers, scheduler=scheduler, progress=progress, force=force)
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
