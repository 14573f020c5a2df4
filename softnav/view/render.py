"""Frames of a run: the virtual camera view, the body in the cavity, the error trace.

Renderer (the choice, measured on this 2-core machine, docs/view.md): matplotlib's Agg
canvas with the static layer drawn once and blitted. Everything that does not move (axes,
labels, the cavity and the whole target path in the outside view, the error traces) is
rendered once into a background; per frame the background is restored and only the moving
artists are drawn (the ray-cast camera image as one ``imshow``, the body's quads as one
``PolyCollection``, lines, markers, the cursor). pyvista/VTK was not used: it is not a
dependency, it needs an offscreen OpenGL (OSMesa/EGL) build to run headless, and the scene
(one ray-cast image, a few hundred quads, lines) is small enough for Agg: ~40 ms a frame.

Frames are deterministic for a given log: no clock, no random numbers; the same log and
settings give the same pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav._optional import require
from softnav.view.scene import OrthoView, Shot, cast_image, fov_footprint, shade_quads
from softnav.view.status import LEVEL_COLOURS, RunState, log_state

#: the wall-force and force-estimate arrows' length per newton (mm/N): 0.1 N is 10 mm
WALL_ARROW_MM_PER_N = 100.0


@dataclass(frozen=True)
class ViewSettings:
    """Render settings (the config's ``view`` section plus runtime choices)."""

    fps: float | None = None  # None: one frame per logged step, played at the log's rate
    camera_half_angle_deg: float = 35.0
    camera_pixels: int = 160
    grid_mm: float = 10.0
    trail_s: float = 2.0
    width_px: int = 1280
    height_px: int = 720
    azimuth_deg: float = -60.0
    elevation_deg: float = 15.0


def frame_steps(time_s: np.ndarray, fps: float | None) -> np.ndarray:
    """Log rows shown by each frame: every row (``fps`` None), or for frame ``i`` at
    ``t_i = t_0 + i / fps`` the last row with ``time_s <= t_i``."""
    t = np.asarray(time_s, float)
    if fps is None or t.size == 0:
        return np.arange(t.size)
    n = math.floor((t[-1] - t[0]) * fps + 1e-9) + 1
    ti = t[0] + np.arange(n) / fps
    return np.clip(np.searchsorted(t, ti + 1e-9, side="right") - 1, 0, t.size - 1)


def frame_times(time_s: np.ndarray, fps: float | None) -> np.ndarray:
    """The time whose state (:func:`softnav.view.status.log_state`) each frame of
    :func:`frame_steps` shows: its row's time (``fps`` None) or ``t_0 + i / fps``; the last
    frame shows the end of the log (``inf``: the stop, its vent and a refused reading come
    after the last logged step)."""
    t = np.asarray(time_s, float)
    rows = frame_steps(t, fps)
    times = t[rows] if fps is None else t[0] + np.arange(rows.size) / fps
    if times.size:
        times[-1] = np.inf
    return times


class Renderer:
    """Renders frame ``i`` of a run to an RGB array.

    Parameters
    ----------
    steps : dict
        The ``/track`` datasets of a track (or teleop) log.
    cavity : softnav.geometry.cavity.Cavity
    body : SweepBody or ArcBody
        The deformed-body model (``body.source`` is written in the frame).
    settings : ViewSettings
    title : str
    events : dict, optional
        The ``/events`` columns of the log: the status strip's pump, fault and tracker
        (:mod:`softnav.view.status`); without them the strip shows the steps only.
    ceiling_kpa : float
        The pressure ceiling of the run's commands (softnav.config.pressure_ceiling_kpa):
        the strip names the chambers at it.
    simulated : bool
        The robot was simulated: its true pointing error is drawn, "true (simulated)".
    """

    def __init__(
        self,
        steps: dict,
        cavity,
        body,
        settings: ViewSettings,
        title: str = "",
        events: dict | None = None,
        ceiling_kpa: float = float("inf"),
        simulated: bool = False,
    ) -> None:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import PolyCollection
        from matplotlib.figure import Figure

        self.s, self.cavity, self.body, self.cfg = steps, cavity, body, settings
        self.events = events if events is not None else {k: np.zeros(0) for k in ("time_s", "device", "kind", "detail")}
        self.ceiling_kpa, self.simulated = float(ceiling_kpa), bool(simulated)
        self.t = np.asarray(steps["time_s"], float)
        self.frames = frame_steps(self.t, settings.fps)
        self.times = frame_times(self.t, settings.fps)
        self.state = RunState()
        self.extent = math.tan(math.radians(settings.camera_half_angle_deg))
        self.view = OrthoView(settings.azimuth_deg, settings.elevation_deg)
        dpi = 100
        fig = Figure(figsize=(settings.width_px / dpi, settings.height_px / dpi), dpi=dpi, facecolor="white")
        self.fig, self.canvas = fig, FigureCanvasAgg(fig)
        gs = fig.add_gridspec(
            2, 2, height_ratios=[3.2, 1.0], left=0.05, right=0.98, top=0.875, bottom=0.08, hspace=0.28, wspace=0.12
        )
        self.ax_cam, self.ax_out, self.ax_err = (
            fig.add_subplot(gs[0, 0]),
            fig.add_subplot(gs[0, 1]),
            fig.add_subplot(gs[1, :]),
        )
        fig.suptitle(title or "softnav run", fontsize=11, y=0.985)
        self._static_camera()
        self._static_outside()
        self._static_error()
        a: dict[str, Any] = {"animated": True}
        e = self.extent
        self.im = self.ax_cam.imshow(
            np.zeros((2, 2, 3)), extent=(-e, e, -e, e), origin="upper", zorder=0, interpolation="bilinear", **a
        )
        (self.cam_path,) = self.ax_cam.plot([], [], "-", color="#1f5fbf", lw=1.6, zorder=2, **a)
        (self.cam_trail,) = self.ax_cam.plot([], [], "-", color="#f2c200", lw=2.0, zorder=3, **a)
        (self.cam_fov,) = self.ax_cam.plot([], [], "--", color="white", lw=1.2, zorder=3, **a)
        (self.cam_target,) = self.ax_cam.plot([], [], "o", ms=9, mfc="none", mec="#0047ff", mew=2.2, zorder=4, **a)
        (self.cam_point,) = self.ax_cam.plot([], [], "+", ms=14, color="#ffe100", mew=2.2, zorder=5, **a)
        self.cam_text = self.ax_cam.text(
            0.02,
            0.02,
            "",
            transform=self.ax_cam.transAxes,
            color="white",
            fontsize=8,
            va="bottom",
            family="monospace",
            **a,
        )
        self.body_poly = PolyCollection([], closed=True, linewidths=0.2, edgecolors="#444444", zorder=3, **a)
        self.ax_out.add_collection(self.body_poly)
        self.zoom_poly = PolyCollection([], closed=True, linewidths=0.2, edgecolors="#444444", zorder=3, **a)
        self.ax_zoom.add_collection(self.zoom_poly)
        (self.zoom_ray,) = self.ax_zoom.plot([], [], "-", color="#d4a000", lw=1.0, zorder=4, **a)
        (self.out_ray,) = self.ax_out.plot([], [], "-", color="#d4a000", lw=1.0, zorder=4, **a)
        (self.out_fov,) = self.ax_out.plot([], [], "-", color="#555555", lw=0.9, zorder=4, **a)
        (self.out_trail,) = self.ax_out.plot([], [], "-", color="#f2c200", lw=1.8, zorder=5, **a)
        (self.out_target,) = self.ax_out.plot([], [], "o", ms=7, mfc="none", mec="#0047ff", mew=2, zorder=6, **a)
        (self.out_point,) = self.ax_out.plot([], [], "+", ms=11, color="#d4a000", mew=2, zorder=6, **a)
        self.cursor = self.ax_err.axvline(self.t[0] if self.t.size else 0.0, color="k", lw=1.0, **a)
        (self.err_dot,) = self.ax_err.plot([], [], "o", color="#c0392b", ms=5, **a)
        self.err_text = self.ax_err.text(
            0.995, 0.92, "", transform=self.ax_err.transAxes, ha="right", va="top", fontsize=8, family="monospace", **a
        )
        box = {"boxstyle": "round,pad=0.3", "ec": "none", "fc": LEVEL_COLOURS["off"]}
        self.strip = [
            fig.text(0.05, 0.935, "", fontsize=8.5, color="white", va="center", ha="left", bbox=dict(box), **a)
            for _ in range(4)
        ]
        self.animated = [
            *self.strip,
            self.im,
            self.cam_path,
            self.cam_fov,
            self.cam_trail,
            self.cam_target,
            self.cam_point,
            self.cam_text,
            self.body_poly,
            self.zoom_poly,
            self.zoom_ray,
            self.out_ray,
            self.out_fov,
            self.out_trail,
            self.out_target,
            self.out_point,
            *self._force_arrows(),
            self.cursor,
            self.err_dot,
            self.err_text,
        ]
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)

    # --------------------------------------------------------------- static layer

    def _static_camera(self) -> None:
        ax, e = self.ax_cam, self.extent
        ax.set_xlim(-e, e)
        ax.set_ylim(-e, e)
        ax.set_aspect("equal")
        ax.set_facecolor("black")
        ax.set_title("virtual camera (tip axis): target path, target o, pointing +, FOV - -", fontsize=9)
        ax.set_xlabel("image x  (+x_L, tan of view angle)", fontsize=8)
        ax.set_ylabel("image y  (+y_L)", fontsize=8)
        ax.tick_params(labelsize=7)

    def _static_outside(self) -> None:
        ax, v = self.ax_out, self.view
        ax.set_aspect("equal")
        ax.set_facecolor("#f4f4f4")
        ax.set_title(f"outside view; body: {self.body.source}", fontsize=8)
        ax.tick_params(labelsize=7)
        c = self.cavity
        target = np.asarray(self.s["target_mm"], float)
        pts = [np.zeros((1, 3)), target[np.all(np.isfinite(target), axis=1)]]
        if hasattr(c, "radius_mm"):  # sphere: latitude / longitude lines every 15 deg, back half faint
            r, ctr = c.radius_mm, np.asarray(c.center_mm)
            _, _, eye = v.basis
            lines = []
            ang = np.linspace(0, 2 * np.pi, 181)
            for lat in np.radians(np.arange(-75, 76, 15)):
                lines.append(
                    ctr
                    + r
                    * np.stack(
                        [np.cos(lat) * np.cos(ang), np.cos(lat) * np.sin(ang), np.full_like(ang, np.sin(lat))], axis=1
                    )
                )
            for lon in np.radians(np.arange(0, 180, 15)):
                lines.append(ctr + r * np.stack([np.cos(ang) * np.cos(lon), np.cos(ang) * np.sin(lon), np.sin(ang)], 1))
            for ln in lines:
                xy, _ = v.project(ln)
                front = (ln - ctr) @ eye > 0
                ax.plot(np.where(front, np.nan, xy[:, 0]), xy[:, 1], color="#b9a6a2", lw=0.5, zorder=1)
                ax.plot(np.where(front, xy[:, 0], np.nan), xy[:, 1], color="#e4d6d3", lw=0.4, zorder=1)
        elif hasattr(c, "vertices"):
            xy, _ = v.project(c.vertices)
            ax.plot(xy[:, 0], xy[:, 1], ",", color="#b9a6a2", zorder=1)
        xy, _ = v.project(target)
        ax.plot(xy[:, 0], xy[:, 1], "-", color="#1f5fbf", lw=1.2, zorder=2, label="target path")
        base, _ = v.project(np.zeros((1, 3)))
        ax.plot(base[:, 0], base[:, 1], "s", color="k", ms=4, zorder=2)
        allp = np.vstack([*pts, np.array([[0, 0, 70.0]])])
        xy, _ = v.project(allp)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        mid, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.15 + 10.0
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_xlabel("mm", fontsize=8)
        # the body at a readable scale: an inset on the base, fixed for the run
        length = float(
            getattr(self.body, "length", 0.0) or np.ptp(getattr(self.body, "points", np.zeros((2, 3)))[:, 2])
        )
        zoom = ax.inset_axes((0.64, 0.015, 0.35, 0.46))
        zoom.set_aspect("equal")
        zoom.set_facecolor("white")
        zoom.tick_params(labelsize=6, pad=1)
        zoom.set_title("body (zoom, mm)", fontsize=7, pad=2)
        centre, _ = v.project(np.array([[0.0, 0.0, 0.5 * length]]))
        half = 0.75 * length + 5.0
        zoom.set_xlim(centre[0, 0] - half, centre[0, 0] + half)
        zoom.set_ylim(centre[0, 1] - half, centre[0, 1] + half)
        zoom.plot(base[:, 0], base[:, 1], "s", color="k", ms=3)
        self.ax_zoom = zoom

    def _static_error(self) -> None:
        ax, t = self.ax_err, self.t
        err = np.asarray(self.s["error_mm"], float)
        ax.plot(t, err, color="#c0392b", lw=1.0, label="pointing error (measured)")
        true = np.asarray(self.s.get("true_error_mm", np.full_like(err, np.nan)), float)
        if self.simulated and np.any(np.isfinite(true)):  # only a simulated robot knows its true pose
            ax.plot(t, true, color="#7f8c8d", lw=0.8, label="true (simulated)")
        ax.set_xlim(t[0] if t.size else 0, t[-1] if t.size > 1 else 1)
        finite = err[np.isfinite(err)]
        ax.set_ylim(0, max(1.0, float(np.percentile(finite, 99.5)) * 1.15 if finite.size else 1.0))
        ax.set_xlabel("time (s)", fontsize=8)
        ax.set_ylabel("error (mm)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)

    def _force_arrows(self) -> tuple:
        """Make ``wall_arrow`` and ``estimate_arrow`` and return them: the wall's push on the
        body (plant.contact's ``true_contact_force_n``) and the estimate
        (controller.load_estimation), arrows from the tip in the body's inset."""
        (self.wall_arrow,) = self.ax_zoom.plot([], [], "-", color="#c0392b", lw=2.2, zorder=6, animated=True)
        (self.estimate_arrow,) = self.ax_zoom.plot([], [], "--", color="#8e44ad", lw=1.6, zorder=6, animated=True)
        return self.wall_arrow, self.estimate_arrow

    # --------------------------------------------------------------- moving layer

    @property
    def n_frames(self) -> int:
        """Number of frames of the video."""
        return int(self.frames.size)

    def frame_for_time(self, time_s: float) -> int:
        """The frame showing the last logged step at or before ``time_s``."""
        k = int(np.clip(np.searchsorted(self.t, time_s + 1e-9, side="right") - 1, 0, self.t.size - 1))
        return int(np.clip(np.searchsorted(self.frames, k, side="right") - 1, 0, self.n_frames - 1))

    def _update_camera(self, shot, target, pointing, trail, k: int, fov: float) -> None:
        """The camera panel of step ``k`` and its field of view in the outside view (blank
        where the tip pose gave no camera shot)."""
        if shot is not None:
            self.im.set_data(cast_image(self.cavity, shot, self.extent, self.cfg.camera_pixels, self.cfg.grid_mm))
            path = shot.project(target)
            self.cam_path.set_data(path[:, 0], path[:, 1])
            tr = shot.project(pointing[trail])
            self.cam_trail.set_data(tr[:, 0], tr[:, 1])
            tg = shot.project(target[k])
            self.cam_target.set_data(tg[:, 0], tg[:, 1])
            pt = shot.project(pointing[k])
            self.cam_point.set_data(pt[:, 0], pt[:, 1])
            if np.isfinite(fov):
                phi = np.linspace(0, 2 * np.pi, 73)
                self.cam_fov.set_data(
                    math.tan(math.radians(fov)) * np.cos(phi), math.tan(math.radians(fov)) * np.sin(phi)
                )
                ring = fov_footprint(self.cavity, shot, fov)
                xy, _ = self.view.project(ring)
                self.out_fov.set_data(xy[:, 0], xy[:, 1])
            else:
                self.cam_fov.set_data([], [])
                self.out_fov.set_data([], [])
        else:
            self.im.set_data(np.zeros((2, 2, 3)))
            for ln in (self.cam_path, self.cam_trail, self.cam_target, self.cam_point, self.cam_fov, self.out_fov):
                ln.set_data([], [])

    def _update(self, k: int) -> None:
        s = self.s
        pos, axis = np.asarray(s["tip_position_mm"][k], float), np.asarray(s["tip_axis"][k], float)
        shot = Shot.from_pose(pos, axis)
        target, pointing = np.asarray(s["target_mm"], float), np.asarray(s["pointing_mm"], float)
        t0 = self.t[k] - self.cfg.trail_s
        trail = slice(int(np.searchsorted(self.t, t0)), k + 1)
        fov = float(s["fov_deg"][k]) if "fov_deg" in s else float("nan")
        self._update_camera(shot, target, pointing, trail, k, fov)
        u = np.asarray(s["pressure_kpa"][k], float)
        pts = self.body.deformed(u, pos, axis)
        polys, bright, _ = shade_quads(pts, self.body.quads, self.view)
        colours = np.clip(bright[:, None] * np.array([0.55, 0.78, 0.92]), 0, 1)
        for poly in (self.body_poly, self.zoom_poly):
            poly.set_verts(polys)  # type: ignore[arg-type]  # an (n, 4, 2) array: the fast path
            poly.set_facecolor(colours)
        ray = np.vstack([pos, pointing[k]])
        xy, _ = self.view.project(ray)
        self.out_ray.set_data(xy[:, 0], xy[:, 1])
        self.zoom_ray.set_data(xy[:, 0], xy[:, 1])
        xy, _ = self.view.project(pointing[trail])
        self.out_trail.set_data(xy[:, 0], xy[:, 1])
        xy, _ = self.view.project(target[k])
        self.out_target.set_data(xy[:, 0], xy[:, 1])
        xy, _ = self.view.project(pointing[k])
        self.out_point.set_data(xy[:, 0], xy[:, 1])
        forces = self._update_forces(k, pos)
        err = float(s["error_mm"][k])
        self.cursor.set_xdata([self.t[k], self.t[k]])
        self.err_dot.set_data([self.t[k]], [err])
        pk = ", ".join(f"{v:4.1f}" for v in u)
        self.cam_text.set_text(f"t {self.t[k]:6.2f} s  step {k}\nu [{pk}] kPa  status {s['status'][k]}{forces}")
        self.err_text.set_text(f"t = {self.t[k]:.2f} s   error {err:5.2f} mm")

    def _update_forces(self, k: int, pos: np.ndarray) -> str:
        """The wall-force and estimate arrows of step ``k`` (WALL_ARROW_MM_PER_N, from the
        tip ``pos``) where the log has them; returns their sizes as a line of text."""
        text = ""
        for name, arrow, label in (
            ("true_contact_force_n", self.wall_arrow, "wall"),
            ("force_estimate_n", self.estimate_arrow, "estimate"),
        ):
            f = np.asarray(self.s[name][k], float) if name in self.s else np.zeros(3)
            if not np.linalg.norm(f) > 0:
                arrow.set_data([], [])
                continue
            xy, _ = self.view.project(np.vstack([pos, pos + WALL_ARROW_MM_PER_N * f]))
            arrow.set_data(xy[:, 0], xy[:, 1])
            text += f"  {label} {1e3 * np.linalg.norm(f):.0f} mN"
        return "\n" + text.strip() if text else ""

    def _update_strip(self, time_s: float) -> None:
        """The status strip at ``time_s``: its pieces side by side, each in its level's colour."""
        self.state = log_state(self.s, self.events, time_s, self.ceiling_kpa)
        renderer = self.canvas.get_renderer()
        x = 0.05 * self.fig.bbox.width
        for text, (words, level) in zip(self.strip, self.state.pieces()):
            text.set_text(words)
            text.get_bbox_patch().set_facecolor(LEVEL_COLOURS[level])  # type: ignore[union-attr]
            text.set_x(x / self.fig.bbox.width)
            x = text.get_window_extent(renderer).x1 + 14.0  # the boxes' padding and a gap

    def render(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``i``."""
        k = int(self.frames[i])
        self._update(k)
        self._update_strip(float(self.times[i]))
        self.canvas.restore_region(self.background)
        for a in self.animated:
            self.fig.draw_artist(a)
        self.canvas.blit(self.fig.bbox)
        return np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()


def empty_frame(settings: ViewSettings) -> np.ndarray:
    """A blank frame of the same size (for tests: a rendered frame must differ from it)."""
    return np.full((settings.height_px, settings.width_px, 3), 255, np.uint8)


def write_png(renderer: Renderer, time_s: float, path: Path) -> int:
    """The frame at ``time_s`` as PNG; returns the log row it shows."""
    from PIL import Image

    i = renderer.frame_for_time(time_s)
    Image.fromarray(renderer.render(i)).save(path)
    return int(renderer.frames[i])


def write_video(renderer: Renderer, path: Path, fps: float, progress: bool = False) -> int:
    """Every frame into ``.mp4`` (H.264 through imageio-ffmpeg) or ``.gif`` (Pillow); returns the count."""
    path = Path(path)
    bar = _Bar(progress, renderer.n_frames, f"view -> {path.name}")
    try:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            frames = []
            for i in range(renderer.n_frames):
                frames.append(Image.fromarray(renderer.render(i)).convert("P", palette=Image.Palette.ADAPTIVE))
                bar.advance()
            frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
        else:
            imageio_ffmpeg = require("imageio_ffmpeg", "video", "an MP4 video (softnav view -o *.mp4)")
            h, w = renderer.cfg.height_px, renderer.cfg.width_px
            writer = imageio_ffmpeg.write_frames(
                str(path),
                (w, h),
                fps=fps,
                codec="libx264",
                quality=7,
                pix_fmt_out="yuv420p",
                macro_block_size=8,
                output_params=["-preset", "veryfast"],  # measured: 8 ms a 720p frame, 23 at the default preset
            )
            writer.send(None)
            try:
                for i in range(renderer.n_frames):
                    writer.send(np.ascontiguousarray(renderer.render(i)))
                    bar.advance()
            finally:
                writer.close()
    finally:
        bar.close()
    return renderer.n_frames


class _Bar:
    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self._p = None
        if enabled:
            from rich.progress import Progress

            self._p = Progress(transient=True)
            self._p.start()
            self._task = self._p.add_task(label, total=total)

    def advance(self) -> None:
        if self._p is not None:
            self._p.advance(self._task)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
