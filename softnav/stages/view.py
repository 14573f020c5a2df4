"""Stage ``view``: track.h5 (or teleop.h5) + sweep.h5 -> a video, one frame, or a ParaView series.

The frame (docs/view.md): left the virtual camera at the measured tip (the cavity ray cast
with a checker grid, the target path, the current target, the pointing point and its trail,
the kinematic FOV cone's footprint), right the robot's deformed body in the cavity, below
the error trace with a cursor (the true error of a simulated robot labelled "true
(simulated)"), and above them the status strip: the pump armed or vented, a latched fault,
the chambers at the pressure ceiling and the tracker's state (softnav.view.status). The
body comes from the sweep's stored displacements (``sweep.store_displacements: true``)
interpolated at the measured pressures
(:class:`softnav.view.scene.SweepBody`), else a constant-curvature tube through the
tracker's axis (:class:`softnav.view.scene.ArcBody`); the frame names the source.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config, pressure_ceiling_kpa
from softnav.errors import InputError
from softnav.io.files import check_output
from softnav.stages.base import Flag, RunContext, Stage, Summary, config_files, flags, need, option

log = logging.getLogger(__name__)

__all__ = ["VIDEO_SUFFIXES", "ViewOptions", "ViewStage", "ViewSummary", "load_body", "settings_of"]

VIDEO_SUFFIXES = (".mp4", ".gif")


@dataclass(frozen=True)
class ViewSummary(Summary):
    """A render: the frames drawn, the duration, the body's source (the sweep's stored
    displacements or an arc), ``pvd`` the ParaView series written, ``row`` the log row of a
    single frame (.png)."""

    frames: int
    seconds: float
    body_source: str
    pvd: Path | None = None
    row: int | None = None

    def line(self) -> str:
        """The frames (or the one frame's step), the duration, the body's source and the files."""
        what = f"frame of step {self.row}" if self.row is not None else f"{self.frames} frames"
        extra = f" + ParaView series {self.pvd}" if self.pvd is not None else ""
        return f"view: {what} in {self.seconds:.1f} s (body: {self.body_source}) -> {self.output}{extra}"


def settings_of(cfg: Config, fps: float | None = None):
    """The renderer's settings from ``cfg.view``; ``fps`` (``--fps``) replaces ``view.fps``."""
    from softnav.view.render import ViewSettings

    v = cfg.view
    return ViewSettings(
        fps=fps if fps is not None else v.fps,
        camera_half_angle_deg=v.camera_half_angle_deg,
        camera_pixels=v.camera_pixels,
        grid_mm=v.grid_mm,
        trail_s=v.trail_s,
        width_px=v.width_px,
        height_px=v.height_px,
        azimuth_deg=v.azimuth_deg,
        elevation_deg=v.elevation_deg,
    )


def load_body(cfg: Config, sweep_path: Path | None):
    """The body model: :class:`SweepBody` from a sweep with stored displacements (its mesh
    rebuilt from ``cfg.robot`` and checked against the sweep's ``mesh_sha256``), else
    :class:`ArcBody`. Drawn in the tracker frame of the cavity and the readings: the
    robot's base frame carried by the config's registration (``calibrate.registration_*``,
    a calibrated config's fitted one; the identity otherwise)."""
    from softnav.control.registration import Registration
    from softnav.view.scene import ArcBody, SweepBody

    g = cfg.robot.geometry
    reg = Registration.from_config(cfg)
    frame = None if reg.is_rigid_identity else (reg.R, reg.t)
    if sweep_path is not None:
        from softnav.io import schema
        from softnav.mesh.build import build_mesh

        data = schema.read_sweep(sweep_path, displacements=True)
        if data.displacement_mm is not None:
            mesh = build_mesh(cfg.robot)
            want = str(data.attrs.get("mesh_sha256", ""))
            if want and want != schema.mesh_sha256(mesh):
                raise InputError(
                    f"{sweep_path}: solved on another mesh (mesh_sha256 {want[:12]}) than the config's robot builds"
                )
            try:
                return SweepBody(mesh, data.samples, data.displacement_mm, data.attrs, cfg.sweep.chambers, frame)
            except ValueError as exc:
                raise InputError(f"{sweep_path}: {exc}") from None
        log.warning("%s stores no displacements (sweep.store_displacements: false): drawing an arc body", sweep_path)
    return ArcBody(g.length_mm, g.outer_radius_mm, frame=frame)


def _output_suffix(output: Path | None, pvd: Path | None, time_s: float | None) -> str:
    """The suffix of ``output`` in lower case ("" without one), checked: something to write,
    a video or .png, and ``--time`` only with a .png."""
    if output is None and pvd is None:
        raise InputError("view: nothing to write (give -o OUT.mp4/.gif/.png and/or --pvd DIR)")
    suffix = Path(output).suffix.lower() if output is not None else ""
    if output is not None and suffix not in (*VIDEO_SUFFIXES, ".png"):
        raise InputError(f"-o {output}: expected a .mp4, .gif or .png file")
    if time_s is not None and output is not None and suffix != ".png":
        raise InputError(f"--time {time_s}: a single frame needs -o FILE.png (got {output})")
    return suffix


@dataclass(frozen=True)
class ViewOptions:
    """The options of ``softnav view`` (and of a pipeline's view stage)."""

    time_s: float | None = option("--time", help="Time (s) of the frame for a .png (default 0).", default=None)
    pvd: Path | None = option("--pvd", help="Also write a ParaView time series into this folder.", default=None)
    fps: float | None = option("--fps", help="Frames per second (default: one frame per logged step).", default=None)

    def __post_init__(self) -> None:
        if self.fps is not None and not self.fps > 0:
            raise InputError(f"--fps {self.fps}: must be > 0")


class ViewStage(Stage):
    """Renders a run: ``output`` .mp4 / .gif (every frame) or .png (the frame at ``time_s``)."""

    name = "view"
    output = "view.mp4"
    sections = ("robot", "cavity", "view")
    inputs = ("sweep", "track")

    Options = ViewOptions
    command_help = "Watch a run: virtual camera view, the deformed body in the cavity, the error trace."
    config_help = "Config YAML of the run (robot, cavity, view)."
    input_flags = flags(
        track=Flag(("--track",), "track.h5 (or teleop.h5) of the run.", ...),
        sweep=Flag(("--sweep",), "sweep.h5 with stored displacements (the deformed body); without: an arc body."),
    )
    output_flag = Flag(("-o", "--output"), "OUT.mp4 / .gif (the run) or OUT.png (a frame).")
    #: a bar only on a terminal
    context_flags = flags(progress=Flag(("--progress/--no-progress",), "Show a progress bar.", True))

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``cavity.mesh_file`` of a mesh cavity: the camera view is ray cast on it."""
        return config_files(cfg, ("cavity.mesh_file",), base_dir)

    def run(
        self,
        cfg: Config,
        inputs: Mapping[str, Path],
        output: Path | None,
        ctx: RunContext,
    ) -> ViewSummary:
        """Render ``inputs["track"]`` (the body from ``inputs["sweep"]`` where given) to the
        video or the frame ``output`` (written to a hidden sibling and renamed into place)
        and/or the ParaView series ``--pvd``.

        Raises
        ------
        InputError
            Nothing to write, an ``output`` suffix other than .mp4, .gif, .png, ``--time``
            without a .png, or a log without steps.
        """
        from softnav.geometry.cavity import cavity_from_config
        from softnav.io import schema
        from softnav.view.render import Renderer, write_png, write_video
        from softnav.view.status import is_simulated

        t_start = time.monotonic()
        opts: ViewOptions = self.options_in(ctx)
        time_s, fps = opts.time_s, opts.fps
        pvd = None if opts.pvd is None else check_output(opts.pvd, folder=True, option="--pvd")
        progress = bool(ctx.progress) and sys.stderr.isatty()
        suffix = _output_suffix(output, pvd, time_s)
        track_path = need(inputs, "track", self.name)
        data = schema.read_run(track_path)
        if data.n_steps < 1:
            raise InputError(f"{track_path}: the log has no steps")
        sweep = inputs.get("sweep")
        body = load_body(cfg, Path(sweep) if sweep else None)
        cavity = cavity_from_config(cfg.cavity, ctx.base_dir)
        settings = settings_of(cfg, fps)
        title = f"{cfg.name}: {Path(track_path).name} ({data.attrs.get('status', '')}, {data.n_steps} steps)"
        # the ceiling the run's commands were clipped to: the file's, else the config's
        ceiling = float(data.attrs.get("pressure_ceiling_kpa", pressure_ceiling_kpa(cfg)))
        renderer = Renderer(
            data.steps, cavity, body, settings, title, data.events, ceiling, simulated=is_simulated(data.attrs)
        )
        row, frames = None, renderer.n_frames
        if output is not None:
            output = Path(output)
            output.parent.mkdir(parents=True, exist_ok=True)
            # written to a hidden sibling (same suffix: it names the format) and renamed into
            # place, so an interrupted render never leaves a truncated video at OUT
            tmp = output.with_name(f".{output.stem}.tmp-{os.getpid()}{output.suffix}")
            try:
                if suffix == ".png":
                    row = write_png(renderer, float(time_s or 0.0), tmp)
                    frames = 1
                else:
                    rate = settings.fps or float(data.attrs.get("rate_hz", 20.0))
                    write_video(renderer, tmp, rate, progress=progress)
                os.replace(tmp, output)
            finally:
                tmp.unlink(missing_ok=True)
        pvd_path: Path | None = None
        if pvd is not None:
            from softnav.view.pvd import write_pvd
            from softnav.view.render import _Bar

            bar = _Bar(progress, renderer.n_frames, "ParaView series")
            try:
                pvd_path = Path(write_pvd(Path(pvd), data.steps, cavity, body, renderer.frames, bar)["series"])
            finally:
                bar.close()
        written = output if output is not None else pvd_path
        assert written is not None  # the first check wants -o or --pvd
        return ViewSummary(
            output=written,
            frames=frames,
            seconds=time.monotonic() - t_start,
            body_source=body.source,
            pvd=pvd_path,
            row=row,
        )
