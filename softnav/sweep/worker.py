"""Sweep tasks: pure, picklable functions run on any executor.

A task is a chain of grid points (one spine point, or the rest of a grid row). It
carries what a fresh process needs: the normalised robot+solver+sweep config (JSON),
the points, and the journal folder from which it reads its start state and to which it
writes each finished point. Each process builds the FEM model once per config and keeps
it (with its PARDISO symbolic analysis) for all later tasks.

Continuation (why): from a converged neighbour at pressure p0 the start guess is the
tangent predictor u0 = u(p0) + dU/du (p - p0) (dU/du comes free from the neighbour's
sensitivity solve); on the default paper robot [10, 0, 0] kPa from rest takes 29 Newton
iterations (8 load increments), a point from its neighbour 10.4 on average (the paper
sweep's 91 points); both reach the same equilibrium (tests). A second-order term along
the row, from the change of dU/du between the two previous points, was used on grids finer
than 4 kPa until commit a3b5ef4 (on the Q1 paper grid it saved 1 of 5 iterations); on the
20-node paper sweep it took 1110 Newton iterations against 949 without it (407 s against 317 s),
and 10 of its points took 11-22 s against at most 9 s: the solve from the predicted state
failed and was repeated from the other neighbour (docs/sweep.md, "Speed").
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
        from softnav.fem.loads import TipLoad
        from softnav.fem.solve import Newton

        model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
        # a zero tip force: no load, but its unit loads give every sample its tip compliance
        model.terms.append(TipLoad(model, (0.0, 0.0, 0.0)))
        _MODELS.clear()
        hit = _MODELS[config_json] = (model, cfg, Newton(model))
    return hit


def _restore(model, start: dict) -> None:
    model.set_displacement(start["u"])


def _predict(model, start, p) -> None:
    """Start guess from the converged ``start``: the tangent predictor dU/du (p - p0)."""
    model.advance(start["dU"] @ (p - np.asarray(start["pressure_kpa"], float)))  # a linearised Newton step


def _attempt(model, cfg, newton, p, start, increments=None, predictor=True):
    """Newton (with cut-back) for ``p`` from the converged ``start`` (None: from rest)."""
    if start is None:
        from softnav.fem.solve import reset_to_rest

        reset_to_rest(model)
        newton.p_kpa, newton.gscale = np.zeros_like(p), 0.0
        return newton.solve(p, increments=increments or cfg.solver.increments, with_sensitivity=True)
    _restore(model, start)
    newton.p_kpa, newton.gscale = np.asarray(start["pressure_kpa"], float).copy(), 1.0
    if predictor:
        _predict(model, start, p)
    return newton.solve(p, increments=increments or 1, with_sensitivity=True)


def _result(model, res, index, p, task, attempts, label, t0) -> dict:
    from softnav.fem.kernels import chamber_volume

    out = {
        "index": index,
        "pressure_kpa": p,
        "converged": bool(res.converged),
        "newton_iterations": int(res.newton_iterations),
        "residual": float(res.residual),
        "message": res.message,
        "attempts": attempts,
        "start": label,
    }
    if res.converged:
        pose = res.pose
        x = model.mesh.points + model.u
        out.update(
            tip_position_mm=pose.position_mm,
            tip_axis=pose.axis,
            tip_rotation=pose.rotation,
            bending_deg=pose.bending_deg,
            steering_deg=pose.steering_deg,
            dpos_du=res.dpos_du,
            daxis_du=res.daxis_du,
            dpos_df=res.dpos_df,
            daxis_df=res.daxis_df,
            chamber_volume_mm3=np.array([chamber_volume(x[f]) for f in model.mesh.pressure_faces]),
            state={"pressure_kpa": p.copy(), "u": model.u.copy()},
        )
        if task.get("store_displacement"):
            out["displacement_mm"] = model.u.astype(np.float32)
    out["solve_seconds"] = time.perf_counter() - t0
    return out


def _peak_rss_mb() -> float:
    """Peak resident memory of this process image (MB). Linux: VmHWM, the high-water mark
    of the current address space; getrusage's ru_maxrss would also count the image of
    the process this one was forked from before its exec (a big benchmark parent made a
    fresh sweep process look 258 MB instead of 89 MB)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:  # pragma: no cover - not Linux
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def solve_chain(task: dict) -> list[dict]:
    """Solve a chain of grid points in order, each from the previous converged one.

    task: config_json, journal_dir, points [{index, pressure_kpa, alternate}], start_index
    (journaled point the chain starts from, or None = from rest), store_displacement.
    Every finished point is journaled at once (atomic rename), so a kill loses only the
    point in progress. Retry ladder for a point that fails from its predecessor: the
    alternate neighbour (journaled, 4 increments, no predictor), then from rest. A point
    that still fails is journaled as not converged and the chain continues from the last
    converged state. Returns small summaries (index, converged, iterations, seconds).
    """
    from softnav.sweep.journal import Journal

    model, cfg, newton = _model(task["config_json"])
    journal = Journal(directory=task["journal_dir"])
    start = journal.state(task["start_index"]) if task.get("start_index") is not None else None
    summaries = []
    for pt in task["points"]:
        t0 = time.perf_counter()
        newton.timing = dict.fromkeys(newton.timing, 0.0)
        p = np.asarray(pt["pressure_kpa"], float)
        label = "predecessor" if start is not None else "rest"
        res, attempts = _attempt(model, cfg, newton, p, start), 1
        if not res.converged and start is not None:
            alt = pt.get("alternate")
            alt_state = journal.state(alt) if alt is not None and journal.path(alt).exists() else None
            if alt_state is not None:
                res, attempts, label = (
                    _attempt(model, cfg, newton, p, alt_state, increments=4, predictor=False),
                    2,
                    "alternate",
                )
            if not res.converged:
                res, attempts, label = _attempt(model, cfg, newton, p, None), 3, "rest"
        out = _result(model, res, pt["index"], p, task, attempts, label, t0)
        if res.converged:
            out["state"]["dU"] = newton.dU_dp.copy()
            start = out["state"]
        journal.write(out)
        summaries.append(
            {
                k: out[k]
                for k in ("index", "converged", "newton_iterations", "residual", "solve_seconds", "message", "attempts")
            }
        )
        summaries[-1]["peak_rss_mb"] = _peak_rss_mb()
    return summaries
