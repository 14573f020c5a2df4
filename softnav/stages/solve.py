"""Command ``solve`` (not a pipeline stage: it writes no cached output): one quasi-static FEM
solve of ``cfg.robot`` from rest at a pressure vector, with the tip pose and its exact
sensitivities; with ``--rom`` the reduced model's solve (rom.h5 of ``softnav rom``); with
``--table`` the prediction of a sweep's table (its Hermite interpolant,
:class:`softnav.lookup.interp.PoseMap`), the same JSON keys with ``model: "table"``."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.io.meshio_export import write_vtu
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags, option
from softnav.stages.rom import load_rom

__all__ = [
    "SolveOptions",
    "SolveStage",
    "SolveSummary",
    "check_pressure",
    "contact_json",
    "rom_solve",
    "solve",
    "table_solve",
    "wall_from_config",
]


@dataclass(frozen=True)
class SolveSummary(Summary):
    """A solve, of the full FEM model (``model`` its Model, for the wrap's thread tensions) or of the
    reduced one (``result`` a RomResult; with ``full_residual`` the full model's residual
    at the reconstructed state); :meth:`line` is the JSON object with ``as_json_line``.

    ``output`` is the deformed mesh written (``--vtu``), or None."""

    cfg: Config
    result: Any  # softnav.fem.solve.SolveResult or softnav.rom.model.RomResult
    model: Any = None  # softnav.fem.model.Model of a full solve
    reduced: bool = False
    table: bool = False  # a table's prediction (``result`` a TableResult)
    full_residual: float | None = None
    full_residual_relative: float | None = None
    as_json_line: bool = False
    contact: Any = None  # softnav.fem.contact.ContactState of a --contact solve

    @property
    def converged(self) -> bool:
        """The Newton solve (full or reduced) converged."""
        return bool(self.result.converged)

    @property
    def failed(self) -> bool:
        """Not converged (exit code 1)."""
        return not self.converged

    def as_json(self) -> dict:
        """The ``softnav solve --json`` object (:func:`solve_json`), with the full residual of
        a reduced solve where computed and the range of the wrap's thread tension (N) of a converged full solve
        (None for a table's prediction, which has the FEM solve's keys)."""
        out = solve_json("table" if self.table else "rom" if self.reduced else "fem", self.result, self.cfg)
        if self.full_residual is not None:
            out.update(full_residual=self.full_residual, full_residual_relative=self.full_residual_relative)
        if self.table:  # the FEM solve's keys: a table knows no thread tensions
            out["truss_force_n"] = None
        if self.result.converged and self.model is not None:
            forces = _thread_tensions(self.model)
            if forces is not None and forces.size:
                out["truss_force_n"] = [float(forces.min()), float(forces.max())]
        if self.result.converged and getattr(self.result, "dpos_df", None) is not None:
            out.update(dpos_df_mm_per_n=self.result.dpos_df.tolist(), daxis_df_per_n=self.result.daxis_df.tolist())
        if self.result.converged and self.contact is not None:
            out.update(contact_json(self.contact, self.model))
        return out

    def line(self) -> str:
        """The JSON object (``--json``), or the tip position, axis, angles and Newton
        iterations, or ``NOT CONVERGED`` with the solver's message and residual."""
        if self.as_json_line:
            return json.dumps(self.as_json())
        res = self.result
        if not res.converged:
            return f"NOT CONVERGED: {res.message}; residual {res.residual:.3g}"
        out = self.as_json()
        tip, axis = [round(v, 3) for v in out["tip_position_mm"]], [round(v, 4) for v in out["tip_axis"]]
        angles = f"bending {out['bending_angle_deg']:.2f} deg, steering {out['steering_angle_deg']:.2f} deg"
        if self.table:
            return f"table: tip {tip} mm, axis {axis}, {angles} ({res.message}, {res.seconds * 1e3:.2f} ms)"
        if not self.reduced:
            wall = ""
            if self.contact is not None:
                wall = f"; wall force {out['contact_force_n']:.4g} N, min gap {out['min_gap_mm']:.4g} mm"
            return (
                f"tip {tip} mm, axis {axis}, {angles} ({res.newton_iterations} Newton iterations, {res.seconds:.2f} s)"
                + wall
            )
        extra = "" if self.full_residual is None else f", full-model residual {self.full_residual:.3g} N"
        return (
            f"rom: tip {tip} mm, axis {axis}, {angles} "
            f"({out['newton_iterations']} Newton iterations, {out['seconds'] * 1e3:.2f} ms{extra})"
        )


@dataclass(frozen=True)
class SolveOptions:
    """The options of ``softnav solve``."""

    pressure: str = option(
        "--pressure", "-p", help="Chamber pressures in kPa, comma separated: P1,P2,P3.", default="", required=True
    )
    as_json: bool = option("--json", help="Print one JSON object.", default=False)
    full_residual: bool = option(
        "--full-residual", help="With --rom: the full model's residual at the reconstructed state.", default=False
    )
    tip_force: str = option(
        "--tip-force", help="A force on the tip face in N, robot base frame, comma separated: FX,FY,FZ.", default=""
    )
    contact: bool = option(
        "--contact", help="The body's outer surface in contact with the cavity wall (cavity section).", default=False
    )

    @property
    def pressure_kpa(self) -> list[float]:
        """``pressure`` as numbers; an InputError names the flag."""
        try:
            return [float(v) for v in self.pressure.split(",")]
        except ValueError:
            raise InputError(f"--pressure {self.pressure!r}: expected comma-separated numbers in kPa") from None

    @property
    def tip_force_n(self) -> np.ndarray | None:
        """``tip_force`` as (3,) N, or None without the flag; an InputError names the flag."""
        if not self.tip_force:
            return None
        try:
            f = np.array([float(v) for v in self.tip_force.split(",")])
        except ValueError:
            f = np.zeros(0)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise InputError(f"--tip-force {self.tip_force!r}: expected three finite numbers FX,FY,FZ in N")
        return f


class SolveStage(Stage):
    """One solve from rest (a command, not a pipeline stage: nothing of it is cached)."""

    name = "solve"
    output = "solve.vtu"
    sections = ("robot", "solver", "cavity")  # the cavity: the wall of --contact
    Options = SolveOptions
    command_help = "Solve one quasi-static FEM case from rest; print the tip pose."
    input_flags = flags(
        rom=Flag(("--rom",), "Solve this reduced model (rom.h5 of `softnav rom`) instead."),
        table=Flag(("--table",), "Predict from this sweep's table (sweep.h5, its Hermite interpolant) instead."),
    )
    output_flag = Flag(("--vtu",), "Write the deformed mesh (VTU) here.")

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path | None, ctx: RunContext) -> SolveSummary:
        """Solve at ``--pressure`` the full model, or the reduced one of ``inputs["rom"]``;
        a converged solve writes its deformed mesh to ``output`` (``--vtu``) when given."""
        opts: SolveOptions = self.options_in(ctx)
        p = opts.pressure_kpa
        rom, table = inputs.get("rom"), inputs.get("table")
        if rom is not None and table is not None:
            raise InputError("--rom and --table: give one of them")
        if (rom is not None or table is not None) and (opts.tip_force or opts.contact):
            which = "--rom: the reduced model" if rom is not None else "--table: the table"
            raise InputError(f"{which} has no tip load or contact (drop --tip-force / --contact)")
        if table is not None:
            if output is not None:
                raise InputError(f"--vtu {output}: a table's prediction has no deformed mesh")
            return replace(table_solve(cfg, Path(table), p), as_json_line=opts.as_json)
        if rom is None:
            wall = wall_from_config(cfg, ctx.base_dir) if opts.contact else None
            res = solve(cfg, p, tip_force_n=opts.tip_force_n, wall=wall)
            if output is not None and res.converged:
                write_vtu(output, res.model.mesh, res.model.u.copy())
        else:
            res = rom_solve(cfg, Path(rom), p, full_residual=opts.full_residual)
            if output is not None and res.converged:
                reduced, model, _ = load_rom(cfg, Path(rom))
                write_vtu(output, model.mesh, reduced.displacement(res.result.q))
        written = output if output is not None and res.converged else None
        return replace(res, output=written, as_json_line=opts.as_json)


def solve_json(model: str, res, cfg: Config) -> dict:
    """The keys every ``softnav solve --json`` gives, full FEM (``model = "fem"``) or reduced
    (``"rom"``): the solve's status, and when it converged the tip pose, angles and, if
    computed, the tip sensitivities. ``res`` is a SolveResult or a RomResult."""
    out = {
        "model": model,
        "pressure_kpa": res.pressure_kpa.tolist(),
        "u_max_kpa": cfg.robot.u_max_kpa,
        "converged": res.converged,
        "newton_iterations": res.newton_iterations,
        "increments": res.increments,
        "residual": res.residual,
        "seconds": res.seconds,
        "timing": res.timing,
        "message": res.message,
    }
    if res.converged:
        out.update(
            tip_position_mm=res.pose.position_mm.tolist(),
            tip_axis=res.pose.axis.tolist(),
            bending_angle_deg=res.pose.bending_deg,
            steering_angle_deg=res.pose.steering_deg,
        )
        if res.dpos_du is not None:
            out.update(dpos_du_mm_per_kpa=res.dpos_du.tolist(), daxis_du_per_kpa=res.daxis_du.tolist())
    return out


def _thread_tensions(model) -> np.ndarray | None:
    try:
        from softnav.fem.model import fibre_tensions
    except ImportError:
        return None
    return np.asarray(fibre_tensions(model))


def check_pressure(cfg: Config, pressure_kpa) -> np.ndarray:
    """Host-side safety: refuse a pressure vector of the wrong length or outside [0, u_max]."""
    p = np.asarray(pressure_kpa, float)
    n, umax = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    if p.shape != (n,):
        raise InputError(f"--pressure: expected {n} values (one per chamber), got {p.size}")
    bad = ~np.isfinite(p) | (p < 0) | (p > umax)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"--pressure: chamber {k + 1} = {p[k]} kPa outside [0, u_max_kpa = {umax}]")
    return p


def solve(cfg: Config, pressure_kpa, with_sensitivity: bool = True, tip_force_n=None, wall=None) -> SolveSummary:
    """Solve ``cfg.robot`` from rest at ``pressure_kpa`` (N,) kPa; with ``tip_force_n``
    (3,) N a force on the tip face (and the tip compliance), with ``wall`` (a wall of
    :mod:`softnav.fem.contact`) the body in contact with it."""
    from softnav.fem.contact import Contact, solve_with_contact
    from softnav.fem.loads import TipLoad
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, solve_from_rest
    from softnav.mesh.build import build_mesh

    p = check_pressure(cfg, pressure_kpa)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    if tip_force_n is not None:
        model.terms.append(TipLoad(model, tip_force_n))
    if wall is None:
        return SolveSummary(None, cfg, solve_from_rest(model, p, with_sensitivity=with_sensitivity), model)
    contact = Contact(model, wall)
    model.terms.append(contact)
    res = solve_with_contact(Newton(model), contact, p, with_sensitivity=with_sensitivity)
    return SolveSummary(None, cfg, res, model, contact=contact.state(model))


def wall_from_config(cfg: Config, base_dir: Path | None = None):
    """The contact wall of ``cfg.cavity``: its sphere analytically, a mesh cavity through
    its triangles (an InputError names a missing or open mesh file)."""
    from softnav.fem.contact import MeshWall, SphereWall
    from softnav.geometry.cavity import cavity_from_config

    cav = cfg.cavity
    if cav.shape == "sphere":
        x, y, z = cav.center_mm
        return SphereWall((x, y, z), 0.5 * cav.diameter_mm)
    return MeshWall(cavity_from_config(cav, base_dir))


def contact_json(state, model) -> dict:
    """The contact keys of ``softnav solve --contact --json``: the smallest signed gap over
    the outer-surface nodes, the magnitude of the total wall force and the touching region
    (node count, their bounding box in the deformed state, and the force-weighted centre)."""
    from softnav.fem.contact import PENETRATION_TOL_MM

    out: dict[str, Any] = {
        "min_gap_mm": state.min_gap_mm,
        "penetration_tolerance_mm": PENETRATION_TOL_MM,
        "contact_force_n": float(np.linalg.norm(state.total_force_n)),
        "contact_force_vector_n": state.total_force_n.tolist(),
    }
    touching = state.touching
    region: dict[str, Any] = {"nodes": len(touching)}
    if len(touching):
        x = model.mesh.points[touching] + model.u[touching]
        fn = np.linalg.norm(state.force_n, axis=1)
        fn = fn[fn > 0]
        region.update(
            bbox_min_mm=x.min(axis=0).tolist(),
            bbox_max_mm=x.max(axis=0).tolist(),
            center_mm=(fn @ x / fn.sum()).tolist(),
        )
    out["touching"] = region
    return out


def rom_solve(cfg: Config, rom_path: Path, pressure_kpa, full_residual: bool = False) -> SolveSummary:
    """Solve the reduced model of ``cfg`` (rom.h5 at ``rom_path``) from rest at ``pressure_kpa``."""
    p = check_pressure(cfg, pressure_kpa)
    rom, model, _ = load_rom(cfg, Path(rom_path))
    res = rom.newton(cfg.solver).solve(p, with_sensitivity=True)
    fr = frel = None
    if full_residual and res.converged:
        model.set_displacement(rom.displacement(res.q))
        r, _, loads = model.residual(p * 1e-3, 1.0, tangent=False)
        fr = float(np.linalg.norm(r))
        fext = np.linalg.norm(model.f_gravity + sum(pk * 1e-3 * f for pk, f in zip(p, loads)))
        frel = fr / max(float(fext), 1e-300)
    return SolveSummary(None, cfg, res, reduced=True, full_residual=fr, full_residual_relative=frel)


@dataclass(frozen=True)
class TablePose:
    """The tip pose of a table's prediction (the angles as :func:`softnav.fem.solve.tip_pose`)."""

    position_mm: np.ndarray
    axis: np.ndarray
    bending_deg: float
    steering_deg: float


@dataclass(frozen=True)
class TableResult:
    """A table's prediction at ``pressure_kpa``, with the fields :func:`solve_json` reads
    (no Newton solve: 0 iterations, residual 0; ``message`` says which interpolant)."""

    pressure_kpa: np.ndarray
    pose: TablePose
    dpos_du: np.ndarray
    daxis_du: np.ndarray
    seconds: float
    message: str
    converged: bool = True
    newton_iterations: int = 0
    increments: int = 0
    residual: float = 0.0
    timing: dict = field(default_factory=dict)


def table_solve(cfg: Config, sweep_path: Path, pressure_kpa) -> SolveSummary:
    """The table of ``sweep_path`` (sweep.h5 of ``cfg.robot``) at ``pressure_kpa`` (N,) kPa.

    Raises
    ------
    InputError
        An unreadable sweep, or one of another robot (chamber count or mesh).
    """
    import math
    import time

    from softnav.io import schema
    from softnav.lookup.interp import PoseMap
    from softnav.mesh.build import build_mesh

    p = check_pressure(cfg, pressure_kpa)
    data = schema.read_sweep(sweep_path)
    n = np.shape(data.samples["pressure_kpa"])[1]
    if n != p.size:
        raise InputError(f"{sweep_path}: a sweep of {n} chambers, config has {p.size}")
    stored = str(data.attrs.get("mesh_sha256", ""))
    if stored and stored != schema.mesh_sha256(build_mesh(cfg.robot)):
        raise InputError(f"{sweep_path}: mesh_sha256 = {stored[:12]}...: a sweep of another robot than the config's")
    t0 = time.perf_counter()
    try:
        table = PoseMap(data.samples)
    except ValueError as exc:
        raise InputError(f"{sweep_path}: no table of its samples ({exc})") from None
    pred = table.evaluate(p)
    seconds = time.perf_counter() - t0
    a = pred.axis
    bend = math.degrees(math.acos(float(np.clip(a[2], -1.0, 1.0))))
    steer = math.degrees(math.atan2(a[1], a[0])) if math.hypot(a[0], a[1]) > 1e-12 else 0.0
    res = TableResult(
        pressure_kpa=p,
        pose=TablePose(pred.position_mm, a, bend, steer),
        dpos_du=pred.dpos_du,
        daxis_du=pred.daxis_du,
        seconds=seconds,
        message=f"{table.method} interpolant of {sweep_path.name}",
    )
    return SolveSummary(None, cfg, res, table=True)
