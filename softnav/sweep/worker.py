"""One sweep point: a pure, picklable task function run on any executor.

A task carries everything a fresh process (local or a Dask worker on another machine)
needs: the normalised robot+solver config (JSON), the point's pressure, and optionally
a converged start state (displacements, felupe's internal p/J fields, and the tangent
predictor dU/du) from a neighbouring point. Each process builds the FEM model once per
config and keeps it (with its PARDISO symbolic analysis) for all later tasks.

Continuation (why): from a converged neighbour at pressure p0 the start guess is the
first-order predictor u0 = u(p0) + dU/du (p - p0), computed from the converged tangent
the neighbour already factorised for its sensitivities; Newton then usually needs 2-3
iterations for a full grid step, against ~8 increments x 4-5 iterations from rest.
"""

from __future__ import annotations

import time

import numpy as np

_MODELS: dict = {}


def _model(config_json: str):
    """(Model, Config, Newton) for a normalised config, cached per process."""
    hit = _MODELS.get(config_json)
    if hit is None:
        from softnav.config import Config
        from softnav.fem.model import Model
        from softnav.mesh.build import build_mesh

        cfg = Config.model_validate_json(config_json)
        from softnav.fem.solve import Newton

        model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
        _MODELS.clear()
        hit = _MODELS[config_json] = (model, cfg, Newton(model))
    return hit


def _reset(model) -> None:
    model.u[:] = 0.0
    model.solid.results.state = type(model.solid.results.state)(model.field)
    model.solid.results.kinematics = model.solid._extract(model.field)


def _capture(model) -> dict:
    """The solid's internal P0 fields (felupe's state: last displacement, p, J per cell);
    plain arrays, light to pickle and to store (felupe's own checkpoint holds the field)."""
    st = model.solid.results.state
    return {"state_u": st.u.copy(), "state_p": st.p.copy(), "state_J": st.J.copy()}


def _restore(model, start: dict) -> None:
    model.u[:] = start["u"]
    st = model.solid.results.state
    st.u[:], st.p[:], st.J[:] = start["state_u"], start["state_p"], start["state_J"]
    model.solid.results.kinematics = st.F = model.field.extract(out=model.solid.results.kinematics)


def solve_point(task: dict) -> dict:
    """Solve one grid point. ``task`` keys: config_json, index, pressure_kpa (N,),
    start (None = from rest, or dict with pressure_kpa, u, solid, dU), increments,
    store_displacement. Returns a result dict (see ``softnav.sweep.runner``)."""
    from softnav.fem.kernels import chamber_volume

    t0 = time.perf_counter()
    model, cfg, newton = _model(task["config_json"])
    newton.timing = dict.fromkeys(newton.timing, 0.0)
    p = np.asarray(task["pressure_kpa"], float)
    start = task.get("start")
    if start is None:
        _reset(model)
        newton.p_kpa, newton.gscale = np.zeros_like(p), 0.0
        res = newton.solve(p, increments=task.get("increments") or cfg.solver.increments, with_sensitivity=True)
    else:
        _restore(model, start)
        dp = p - np.asarray(start["pressure_kpa"], float)
        if start.get("dU") is not None and task.get("predictor", True):
            model.u.ravel()[:] += start["dU"] @ dp
        newton.p_kpa, newton.gscale = np.asarray(start["pressure_kpa"], float).copy(), 1.0
        res = newton.solve(p, increments=task.get("increments") or 1, with_sensitivity=True)
    out = {
        "index": task["index"],
        "pressure_kpa": p,
        "converged": bool(res.converged),
        "newton_iterations": int(res.newton_iterations),
        "increments": int(res.increments),
        "residual": float(res.residual),
        "message": res.message,
        "start": task.get("start_label", "rest" if start is None else "neighbour"),
    }
    if res.converged:
        pose = res.pose
        x = model.mesh.points + model.u
        out.update(
            tip_position_mm=pose.position_mm, tip_axis=pose.axis, tip_rotation=pose.rotation,
            bending_deg=pose.bending_deg, steering_deg=pose.steering_deg,
            dpos_du=res.dpos_du, daxis_du=res.daxis_du,
            chamber_volume_mm3=np.array([chamber_volume(x[f]) for f in model.mesh.pressure_faces]),
            state={"pressure_kpa": p.copy(), "u": model.u.copy(), **_capture(model), "dU": newton.dU_dp.copy()},
        )
        if task.get("store_displacement"):
            out["displacement_mm"] = model.u.astype(np.float32)
    out["solve_seconds"] = time.perf_counter() - t0
    return out
