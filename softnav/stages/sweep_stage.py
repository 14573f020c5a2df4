"""Stage ``sweep``: config -> sweep.h5 (the parallel, resumable FEM sweep)."""

from __future__ import annotations

from pathlib import Path

from softnav.config import Config
from softnav.sweep.runner import run_sweep


def run(cfg: Config, output: str | Path, workers: int | None = None, scheduler: str | None = None,
        resume: bool = True, progress: bool | None = False, client=None, on_mismatch: str = "refuse") -> dict:
    """Sweep the pressure grid of ``cfg`` into ``output``; see softnav.sweep.runner."""
    executor = None
    if client is not None:
        from softnav.sweep.executors import DaskExecutor

        executor = DaskExecutor(client=client)
    return run_sweep(cfg, output, executor=executor, resume=resume, progress=progress,
                     workers=workers, scheduler=scheduler, on_mismatch=on_mismatch)
