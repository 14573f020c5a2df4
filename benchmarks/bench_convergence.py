"""The discretisation error of a config's mesh: its tip against the mesh with every division doubled.

    python benchmarks/bench_convergence.py CONFIG [--pressure 27.5,0,0] [--levels 1 2] [--order P] [--plant]
    python benchmarks/bench_convergence.py CONFIG --plant --axial 17,4 26,6

The robot of CONFIG (a path, or ``ci`` / ``paper`` for configs/NAME.yaml) is solved from
rest at PRESSURE (kPa; default [u_max/2, 0, ..., 0]) with the config's gravity, on its own
mesh (level 1) and on meshes with every ``robot.divisions`` count times the level
(level 2: every division doubled; ``chamber_segments`` 8 -> 16 keeps its multiple of 8).
Level 1 is solved from rest, the finer levels by Newton at the full load from level 1's
solution interpolated onto their mesh (``--check``: also from rest, to show it is the same
equilibrium; where that start lies outside Newton's basin, from rest: said in "from").
``--plant``: the simulated robot of CONFIG (``plant.robot``) instead of its model.
``--axial A,C ...``: instead of levels, meshes with A axial and C cap layers (the other
divisions the config's), e.g. a simulated robot on its model's axial divisions and on its
own; the refinement ratio of the first two is A_2 / A_1, and the Richardson estimate uses it.
Printed per level: dofs, the tip displacement |x_tip - X_tip| (mm), the bending angle (deg),
Newton iterations and seconds; then the change of level 1 against level 2 (the acceptance
figure: <= 2 % for a shipped config) and the Richardson estimate of the
level-1 error, e_1 = |f_1 - f_2| 2^p / (2^p - 1), with the order p observed from three
levels when given (``--levels 1 2 3``) or ``--order`` (default 1.6: the order
tests/verification/test_convergence.py observes for the 20-node element in bending).
Writes results/reference/benchmarks/convergence_NAME.json and prints it as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DIVISIONS = ("chamber_segments", "wall_layers", "web_layers", "core_layers", "axial_layers", "cap_layers")


def load(name: str):
    from softnav.config import load_config

    path = ROOT / "configs" / f"{name}.yaml"
    return load_config(path if path.exists() else Path(name))


def refined(cfg, level: int):
    """``cfg`` with every division count times ``level``."""
    from softnav.config import Config

    d = cfg.model_dump(mode="json")
    for key in DIVISIONS:
        d["robot"]["divisions"][key] *= level
    return Config.model_validate(d)


def with_axial(cfg, axial: int, cap: int):
    """``cfg`` with ``axial`` axial and ``cap`` cap layers."""
    from softnav.config import Config

    d = cfg.model_dump(mode="json")
    d["robot"]["divisions"].update(axial_layers=axial, cap_layers=cap)
    return Config.model_validate(d)


def tip(cfg, p, start=None) -> dict:
    """Solve ``cfg``'s robot at ``p`` (kPa); the tip figures of one level. From rest, or,
    with ``start`` = (points (n, 3), displacements (n, 3)) of a coarser level's solution,
    by Newton at the full load from that solution interpolated onto this mesh (linear
    by the coarse cells' own shape functions at the fine nodes, each at its nearest point of
    the coarse cells sampled at the fine mesh's parametric spacing): the same equilibrium
    in a fraction of the iterations (``--check``)."""
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, solve_from_rest
    from softnav.mesh.build import build_mesh

    t0 = time.perf_counter()
    mesh = build_mesh(cfg.robot)
    solver = cfg.solver
    if start is not None:
        # the interpolated hoop strains are off by ~5e-4, so the stiff wrap's first Newton
        # steps are large (ci, chamber segments doubled, 10 kPa: 13 iterations): room for them
        solver = solver.model_copy(update={"max_newton": 100})
    model = Model.build(mesh, cfg.robot, solver)
    if start is None:
        res = solve_from_rest(model, p)
    else:
        u = prolong(*start, mesh.points)
        u[mesh.base_nodes] = 0.0
        model.set_displacement(u)
        newton = Newton(model)
        newton.p_kpa, newton.gscale = np.asarray(p, float), 1.0
        res = newton.solve(p, increments=1)
        if not res.converged:  # the interpolated start outside Newton's basin: from rest
            model = Model.build(mesh, cfg.robot, cfg.solver)
            res, start = solve_from_rest(model, p), None
    if not res.converged:
        raise SystemExit(f"level with {model.ndof} dofs did not converge: {res.message}")
    X = mesh.points[mesh.tip_nodes].mean(0)
    return {
        "dofs": int(model.ndof),
        "tip_mm": float(np.linalg.norm(res.pose.position_mm - X)),
        "tip_position_mm": res.pose.position_mm.tolist(),
        "bending_deg": res.pose.bending_deg,
        "newton": res.newton_iterations,
        "seconds": time.perf_counter() - t0,
        "from": "rest" if start is None else "level 1, interpolated",
        "_state": (mesh.points, mesh.hexes, model.u.copy()),
    }


def prolong(P0, cells, U0, points, per_edge: int = 13) -> np.ndarray:
    """Displacements at ``points`` (n, 3) from a coarse solution: the coarse 20-node cells'
    own interpolation, sampled at ``per_edge``^3 parametric points per cell (a fine mesh
    with every division doubled or tripled has its nodes at or next to them), each point
    taking the nearest sample. Returns (n, 3)."""
    from scipy.spatial import cKDTree

    from softnav.fem.solid import HEX20

    t = np.linspace(-1.0, 1.0, per_edge)
    xi = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    N, _ = HEX20.shape(xi)
    Xs = np.einsum("qa,hai->hqi", N, P0[cells]).reshape(-1, 3)
    Us = np.einsum("qa,hai->hqi", N, U0[cells]).reshape(-1, 3)
    _, nearest = cKDTree(Xs).query(points)
    return Us[nearest]


def observed_order(f: list[float], ratio: float = 2.0) -> float:
    """Order p of f = f0 + C h^p through three levels h, h/2, h/3 (bisection)."""
    h = np.array([1.0, 0.5, 1.0 / 3.0])
    d = (f[0] - f[1]) / (f[1] - f[2])
    lo, hi = 0.05, 10.0
    g = lambda p: (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - d
    if g(lo) * g(hi) > 0:
        return float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(lo) * g(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config")
    ap.add_argument("--pressure", default=None, help="chamber pressures in kPa, e.g. 27.5,0,0")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--order", type=float, default=1.6, help="assumed order when only two levels are solved")
    ap.add_argument(
        "--check", action="store_true", help="also solve the finer levels from rest (the same equilibrium?)"
    )
    ap.add_argument(
        "--plant", action="store_true", help="the simulated robot (plant.robot) instead of the model's robot"
    )
    ap.add_argument(
        "--axial", nargs="+", default=None, help="meshes A,C (axial, cap layers) instead of --levels, e.g. 17,4 26,6"
    )
    a = ap.parse_args(argv)
    cfg = load(a.config)
    if a.plant:
        if cfg.plant.robot is None:
            raise SystemExit(f"{a.config}: no plant.robot")
        cfg = cfg.model_copy(update={"robot": cfg.plant.robot, "name": f"{cfg.name}_plant"})
    n = cfg.robot.geometry.n_chambers
    p = [cfg.robot.u_max_kpa / 2] + [0.0] * (n - 1) if a.pressure is None else [float(v) for v in a.pressure.split(",")]
    rows = []
    print(f"{cfg.name}: pressure {p} kPa, gravity {cfg.solver.gravity_m_s2} m/s^2 along {cfg.solver.gravity_direction}")
    print(f"{'level':>5}{'dofs':>8}{'|tip| mm':>12}{'bend deg':>10}{'Newton':>8}{'s':>8}")
    start = None
    meshes = [(s, refined(cfg, s)) for s in a.levels]
    if a.axial:
        meshes = [(spec, with_axial(cfg, *(int(x) for x in spec.split(",")))) for spec in a.axial]
    for s, mesh_cfg in meshes:
        r = dict(level=s, **tip(mesh_cfg, p, start))
        if start is None:
            start = r["_state"]
        del r["_state"]
        if a.check and r["from"] != "rest":
            rest = tip(mesh_cfg, p)
            r["from_rest_tip_mm"], r["from_rest_newton"] = rest["tip_mm"], rest["newton"]
        rows.append(r)
        print(
            f"{s:>5}{r['dofs']:>8}{r['tip_mm']:>12.4f}{r['bending_deg']:>10.3f}{r['newton']:>8}{r['seconds']:>8.1f}",
            flush=True,
        )
    f = [r["tip_mm"] for r in rows]
    order = a.order
    if len(f) >= 3 and a.levels[:3] == [1, 2, 3]:
        h = np.array([1.0, 0.5, 1.0 / 3.0])
        order = observed_order(f[:3])
        if not math.isfinite(order):
            order = float(np.polyfit(np.log(h), np.log(np.abs(np.array(f[:3]) - f[2]) + 1e-300), 1)[0])
    out = {"config": cfg.name, "pressure_kpa": p, "levels": rows, "order": order}
    if a.axial and len(f) >= 2:
        ratio = meshes[1][1].robot.divisions.axial_layers / meshes[0][1].robot.divisions.axial_layers
        change = abs(f[0] - f[1]) / abs(f[1])
        err1 = abs(f[0] - f[1]) * ratio**order / (ratio**order - 1)
        err2 = err1 / ratio**order
        out.update(
            ratio=ratio,
            change=change,
            richardson_error_mm=err1,
            richardson_error_rel=err1 / abs(f[1]),
            richardson_error_2_mm=err2,
            richardson_error_2_rel=err2 / abs(f[1]),
            richardson_change_2_vs_own_2x_rel=err2 * (1 - 2.0**-order) / abs(f[1]),
        )
        print(f"mesh 1 vs mesh 2 (ratio {ratio:.3f}): {100 * change:.2f} %")
        print(
            f"Richardson (order {order:.2f}): mesh 1 {100 * err1 / abs(f[1]):.2f} % short of the limit, "
            f"mesh 2 {100 * err2 / abs(f[1]):.2f} %, and mesh 2 against its own 2x "
            f"{100 * out['richardson_change_2_vs_own_2x_rel']:.2f} %"
        )
    elif len(f) >= 2 and a.levels[:2] == [1, 2]:
        change = abs(f[0] - f[1]) / abs(f[1])
        err1 = abs(f[0] - f[1]) * 2**order / (2**order - 1)
        out.update(change_vs_2x=change, richardson_error_mm=err1, richardson_error_rel=err1 / abs(f[1]))
        print(f"level 1 vs 2x: {100 * change:.2f} % (acceptance <= 2 %)")
        rel = 100 * err1 / abs(f[1])
        print(f"Richardson estimate of the level-1 error (order {order:.2f}): {err1:.4f} mm = {rel:.2f} %")
    target = ROOT / "results" / "reference" / "benchmarks" / f"convergence_{cfg.name}.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
