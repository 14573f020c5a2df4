"""Stage ``report``: sweep.h5 + track.h5 -> the paper's figures 6-9, stats.json, stats.md."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.hashing import content_hash
from softnav.io import schema
from softnav.io.files import write_text
from softnav.report import stats as stats_mod
from softnav.stages.base import Flag, RunContext, Stage, Summary, config_files, flags, need

log = logging.getLogger(__name__)

__all__ = ["ReportStage", "ReportSummary"]

#: Fig. 7 pressures as fractions of u_max on the two swept chambers
FIG7_FRACTIONS = ((0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (1.0, 0.5))


@dataclass(frozen=True)
class ReportSummary(Summary):
    """A report: ``stats`` the error statistics of the main run's tracking phase (the top
    level of stats.json: ``error_mean_mm``, ``error_rms_mm``, ``within_10mm_fraction``, ...)."""

    name: str
    stats: dict
    #: the sweep's held-out table error (stats.json ``table_error``), None if it holds none
    table_error: dict | None = None

    def line(self) -> str:
        """The main run's error mean, std, RMS and max, the share within 10 mm and the steps;
        the table's held-out error (max, RMS) where the sweep holds it."""
        st = self.stats
        table = "" if self.table_error is None else f"; {stats_mod.table_error_line(self.table_error)}"
        return (
            f"{self.name}: error mean {st['error_mean_mm']:.2f} mm, std {st['error_std_mm']:.2f} mm, "
            f"RMS {st['error_rms_mm']:.2f} mm, max {st['error_max_mm']:.2f} mm, "
            f"{100 * st['within_10mm_fraction']:.1f}% within 10 mm ({st['n_steps']} steps){table} -> {self.output}/"
        )


def short_title(cfg: Config) -> str:
    """The figures' title: the config's name and the first 8 digits of its hash."""
    return f"{cfg.name} [{content_hash(cfg)[:8]}]"


def _check_sweep(cfg: Config, data: schema.SweepData, path: Path, mesh) -> None:
    """Refuse a sweep made for another robot (chamber count or mesh hash differ)."""
    n = cfg.robot.geometry.n_chambers
    p = data.samples["pressure_kpa"]
    if p.ndim != 2 or p.shape[1] != n:
        raise InputError(f"{path}: pressure_kpa has {p.shape[1] if p.ndim == 2 else '?'} chambers, config has {n}")
    stored = data.attrs.get("mesh_sha256")
    if stored and stored != schema.mesh_sha256(mesh):
        raise InputError(
            f"{path}: mesh_sha256 = {str(stored)[:12]}...: the sweep was computed on another mesh "
            f"than config {cfg.name!r} builds (robot geometry or divisions differ)"
        )


def _fig7_pressures(cfg: Config) -> np.ndarray:
    n, umax = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    a, b = cfg.sweep.chambers[:2]
    out = np.zeros((len(FIG7_FRACTIONS), n))
    for k, (fa, fb) in enumerate(FIG7_FRACTIONS):
        out[k, a], out[k, b] = fa * umax, fb * umax
    return out


def _label(p) -> str:
    return "p = (" + ", ".join(f"{v:.0f}" for v in p) + ") kPa"


def deformed_shapes(cfg: Config, data: schema.SweepData, mesh, solve_missing: bool = True) -> list:
    """(label, deformed points) for Fig. 7: stored sweep displacements nearest to the chosen
    pressures when the sweep has them, else a few FEM solves from rest."""
    want = _fig7_pressures(cfg)
    disp = data.displacement_mm
    if disp is not None and disp.shape[1] == len(mesh.points):
        rows = schema.grid_rows(data.samples)
        p_solved = data.samples["pressure_kpa"][rows]
        picks = sorted({int(np.argmin(np.linalg.norm(p_solved - w, axis=1))) for w in want})
        return [(_label(p_solved[i]), mesh.points + disp[i]) for i in picks]
    if not solve_missing:
        return [(_label(np.zeros(len(want[0]))) + " (undeformed)", mesh.points)]
    from softnav.fem.model import Model
    from softnav.fem.solve import solve_from_rest

    model = Model.build(mesh, cfg.robot, cfg.solver)
    shapes = []
    for p in want:
        res = solve_from_rest(model, p)
        if res.converged:
            shapes.append((_label(p), model.mesh.points + model.u.copy()))
        else:
            log.warning("Fig. 7: solve at %s did not converge (%s); panel left out", p, res.message)
    return shapes


def _fig6_samples(data: schema.SweepData):
    """The grid's samples (rotational symmetry copies left out), angles NaN where the solve did
    not converge."""
    s = data.samples
    keep = schema.grid_rows(s)
    if not keep.any():
        keep[:] = True
    bad = ~s["converged"].astype(bool)[keep]
    bend, steer = s["bending_deg"][keep].astype(float), s["steering_deg"][keep].astype(float)
    bend[bad] = steer[bad] = np.nan
    return s["pressure_kpa"][keep], bend, steer


def _cavity_surface(cfg: Config, base_dir):
    """(sphere (center, radius) or None, mesh triangles (k, 3, 3) or None) for Fig. 8."""
    if cfg.cavity.shape == "sphere":
        return (cfg.cavity.center_mm, cfg.cavity.diameter_mm / 2), None
    from softnav.geometry.cavity import cavity_from_config

    try:
        cavity = cavity_from_config(cfg.cavity, base_dir)
        return None, getattr(cavity, "triangles", None)
    except ValueError as exc:
        log.warning("Fig. 8: cavity surface not drawn (%s)", exc)
        return None, None


class ReportStage(Stage):
    """Figures 6-9 (PNG + PDF), stats.json and stats.md. Fig. 7 runs a few FEM solves when
    the sweep stored no displacements."""

    name = "report"
    output = "report"
    sections = ("config",)
    inputs = ("sweep", "track")
    #: side by side when the pipeline runs them (stats.json ``closed_loop_nominal``, ...)
    optional_inputs = ("open_loop", "nominal", "calibrate")

    command_help = """The paper's figures 6-9 and error statistics; with the optional runs, the nominal and
    calibrated model, open and closed loop, side by side (stats.json ``closed_loop_nominal``,
    ``open_loop_nominal``, ``closed_loop_calibrated``, ``open_loop_calibrated``; fig_models)."""
    config_help = "Config YAML (the one the sweep and the track run used)."
    input_flags = flags(
        sweep=Flag(("--sweep",), "sweep.h5 (Fig. 6 angle maps, Fig. 7 shapes).", ...),
        track=Flag(("--track",), "track.h5 of a run (Figs. 8, 9 and the statistics).", ...),
        open_loop=Flag(("--open-loop-track",), "track.h5 of the open-loop run of the same table (track --open-loop)."),
        nominal=Flag(("--nominal",), "Folder of the nominal model's runs (track.h5, track_open.h5; stage nominal)."),
        calibrate=Flag(
            ("--calibration",), "Output folder of softnav calibrate: the track is then the calibrated model's."
        ),
    )
    output_flag = Flag(("-o", "--output"), "Output folder: PNG + PDF figures, stats.json, stats.md.", ...)
    solve_missing = True

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``cavity.mesh_file`` of a mesh cavity: Fig. 8 draws its surface."""
        return config_files(cfg, ("cavity.mesh_file",), base_dir)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> ReportSummary:
        """Figures 6-9 (and fig_models beside the optional runs), stats.json and stats.md of
        ``inputs["sweep"]`` and ``inputs["track"]`` into the folder ``output``; with
        ``inputs["calibrate"]`` the calibration's errors as well.

        Raises
        ------
        InputError
            A sweep of another robot (chamber count, mesh), a track with no tracking step,
            or an unreadable calibration.json.
        """
        from softnav.mesh.build import build_mesh
        from softnav.report import figures

        sweep_path, track_path, out = need(inputs, "sweep", self.name), need(inputs, "track", self.name), Path(output)
        data = schema.read_sweep(sweep_path, displacements=True)
        mesh = build_mesh(cfg.robot)
        _check_sweep(cfg, data, sweep_path, mesh)
        st, track = track_stats(track_path)
        runs, curves = self._runs(inputs, st, track)
        out.mkdir(parents=True, exist_ok=True)
        title = short_title(cfg)
        if len(curves) > 1:
            figures.save_figure(figures.fig_model_comparison(curves, title), out, "fig_models")
        p, bend, steer = _fig6_samples(data)
        figures.save_figure(figures.fig6_angle_maps(p, bend, steer, cfg.sweep.chambers[:2], title), out, "fig6_angles")
        shapes = deformed_shapes(cfg, data, mesh, self.solve_missing)
        if shapes:
            figures.save_figure(figures.fig7_deformed_shapes(shapes, mesh.hexes, title), out, "fig7_shapes")
        sphere, tris = _cavity_surface(cfg, ctx.base_dir)
        figures.save_figure(
            figures.fig8_trajectories(track["target_mm"], track["pointing_mm"], sphere, tris, title),
            out,
            "fig8_trajectory",
        )
        figures.save_figure(
            figures.fig9_error(track["time_s"], track["error_mm"], stats_mod.BAND_MM, title), out, "fig9_error"
        )
        doc = dict(st, config=cfg.name, config_sha256=self.config_sha256(cfg), paper=stats_mod.paper_comparison(st))
        doc.update(runs)
        md = stats_mod.stats_markdown(st, f"Tracking statistics: {title}")
        if len(runs) > 1:
            md += "\n## The runs of this path\n\n" + stats_mod.runs_markdown(runs)
        table = stats_mod.table_error(data.attrs)
        if table is not None:
            doc["table_error"] = table
            md += stats_mod.table_error_markdown(table)
        calibration = inputs.get("calibrate")
        if calibration is not None:
            doc["calibration"] = _calibration_summary(Path(calibration))
            md += _calibration_markdown(doc["calibration"])
        write_text(out / "stats.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
        write_text(out / "stats.md", md)
        return ReportSummary(output=out, name=cfg.name, stats=st, table_error=table)

    @staticmethod
    def _runs(inputs: Mapping[str, Path], st: dict, track) -> tuple[dict, dict]:
        """({stats.json key: statistics}, {figure label: (t, error, true error)}) of the main
        run and of the optional ones: the open-loop run of the same table, the nominal
        model's closed- and open-loop runs. With a calibration in the pipeline the main
        model is the calibrated one (keys ``*_calibrated``; issue 13), else ``closed_loop``,
        ``open_loop``."""
        from softnav.control.loop import tracking_mask

        suffix = "_calibrated" if "calibrate" in inputs else ""
        found: list[tuple[str, Path | None]] = [(f"closed_loop{suffix}", None)]
        if inputs.get("open_loop") is not None:
            found.append((f"open_loop{suffix}", Path(inputs["open_loop"])))
        nominal = inputs.get("nominal")
        if nominal is not None:
            found += [("closed_loop_nominal", Path(nominal) / "track.h5")]
            found += [("open_loop_nominal", Path(nominal) / "track_open.h5")]
        runs, curves = {}, {}
        for key, path in found:
            one, steps = (st, track) if path is None else track_stats(path)
            runs[key] = {k: one[k] for k in (*stats_mod.STAT_KEYS, *stats_mod.TRUE_KEYS)}
            keep = tracking_mask(steps["status"])
            label = stats_mod.RUN_LABELS[key]
            curves[label] = (steps["time_s"][keep], steps["error_mm"][keep], steps["true_error_mm"][keep])
        return runs, curves


def track_stats(track_path: Path) -> tuple[dict, dict]:
    """(statistics, steps) of a track.h5: the error and true-error statistics of its
    tracking phase; the approach phase (status "approach") is left out, its length reported."""
    from softnav.control.loop import tracking_mask

    track = schema.read_track(track_path).steps
    keep = tracking_mask(track["status"])
    if not keep.any():
        raise InputError(f"{track_path}: every step is of the approach phase; no tracking to report")
    st = stats_mod.error_stats(track["error_mm"][keep], track["time_s"][keep])
    st.update(stats_mod.true_error_stats(track["true_error_mm"][keep]))
    t_app = track["time_s"][~keep]
    st["approach_steps"] = int((~keep).sum())
    st["approach_duration_s"] = float(track["time_s"][keep][0] - t_app[0]) if t_app.size else 0.0
    return st, track


def _calibration_summary(folder: Path) -> dict:
    """The calibration's prediction errors and (simulated robot) recovered-parameter errors
    from its calibration.json."""
    path = folder / "calibration.json"
    try:
        cal = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the calibration ({exc})") from None
    out = {k: cal.get(k) for k in ("prediction_rms_mm", "prediction_rms_axis_deg", "registration_only_rms_mm")}
    out["parameters"] = {
        name: {k: p.get(k) for k in ("initial", "value", "std", "truth", "relative_error") if k in p}
        for name, p in cal.get("parameters", {}).items()
    }
    reg = cal.get("registration", {})
    out["registration_error"] = {k: v for k, v in reg.items() if k.endswith("_error_mm") or k.endswith("_error_deg")}
    out["seconds"] = cal.get("seconds")
    return out


def _calibration_markdown(c: dict) -> str:
    r = c.get("prediction_rms_mm") or {}

    def f(v) -> str:
        return "-" if v is None else f"{v:.3f}"

    lines = [
        "",
        "## Calibration (tip position prediction RMS, mm)",
        "",
        "| | before | after |",
        "|---|---:|---:|",
        f"| fit points | {f(r.get('fit_before'))} | {f(r.get('fit_after'))} |",
        f"| held-out points | {f(r.get('held_out_before'))} | {f(r.get('held_out_after'))} |",
    ]
    return "\n".join(lines) + "\n"
