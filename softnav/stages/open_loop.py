"""Stage ``open_loop``: lookup.h5 (+ the simulated robot) -> track_open.h5, the
figure-eight in feedforward (issue 13 item 5; ``softnav track --open-loop`` by hand).

The controller acts on the pose its own model predicts at the command it sent
(:class:`softnav.control.openloop.ModelPose`), never on the tracker's, so the tracking
error of this run is the model's error along the path: the cleanest measure of how well
the model (nominal or calibrated) matches the robot. It is the same loop, safety checks
and log as ``track`` (:class:`softnav.stages.track.TrackStage`).

Against the simulated robot it runs on the fake clock (``track.realtime: false``,
:mod:`softnav.plant.direct`: the same firmware and protocol clients, no waiting): with no
feedback there is nothing that real time could change except the wall-clock duration
(the pump, line and hysteresis are simulated on the same clock either way). With
``--port`` (a real robot) it runs in real time.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from softnav.config import Config
from softnav.stages.base import RunContext
from softnav.stages.track import TrackStage, TrackSummary

__all__ = ["OpenLoopStage", "open_loop_config"]


def open_loop_config(cfg: Config) -> Config:
    """``cfg`` with its simulated robot on the fake clock (``track.realtime: false``)."""
    return cfg.model_copy(update={"track": cfg.track.model_copy(update={"realtime": False})})


class OpenLoopStage(TrackStage):
    """The feedforward figure-eight on the controller's table (no tracker feedback)."""

    name = "open_loop"
    output = "track_open.h5"
    #: the fitted play band the feedforward inverts (calibrated.yaml; 0 unless calibrated)
    sections = (*TrackStage.sections, "calibrate.hysteresis_kpa")

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> TrackSummary:
        """:meth:`TrackStage.run` on :func:`open_loop_config` of ``cfg`` with
        ``ctx.open_loop``: the controller acts on its model's pose, not the tracker's."""
        return super().run(open_loop_config(cfg), inputs, output, replace(ctx, open_loop=True))
