"""Mesh convergence of the tip pose (issue 11, part 3): prints the refinement table.

    python studies/convergence_study.py [--config ci|paper|PATH] [--levels 1 2 3]
        [--refine all|axial|segments|layers|section] [--json]

Gravity is switched off (``solver.gravity_m_s2 = 0``) to isolate the discretisation.
For each refinement level s the ``robot.divisions`` counts selected by ``--refine`` are
multiplied by s (``chamber_segments`` 8 -> 8 s keeps its multiple of 8), and one model is
solved (Newton from rest, then continued along the load path):

* bending at 5 kPa (the issue's figure), at u_max/2 and at u_max, chamber 1 alone;
* the tip displacement |x_tip - X_tip| at [u_max/2, 0, 0] (the "done when" pressure);
* the elongation (axial tip displacement) at equal pressures [u_max/2] * N.

Then, per quantity, with h = 1/s: the Richardson limit f0 and the observed order p from
the three finest levels (f = f0 + C h^p, solved for p), the fitted rate
(np.polyfit of log |f - f0| against log h over all levels) and each level's error
against f0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

REFINE = {
    "all": ("chamber_segments", "wall_layers", "web_layers", "core_layers", "axial_layers", "cap_layers"),
    "axial": ("axial_layers", "cap_layers"),
    "segments": ("chamber_segments",),
    "layers": ("wall_layers", "web_layers", "core_layers"),
    "section": ("chamber_segments", "wall_layers", "web_layers", "core_layers"),
}


def refined(
    cfg,
    level: int,
    refine: str = "all",
    gravity: float = 0.0,
    fibre_modulus_mpa: float | None = None,
):
    """The config with the selected division counts times ``level`` and gravity set
    (``fibre_modulus_mpa``: override the wrapping's modulus, e.g. ~0 to take the trusses
    out and see the solid's discretisation error alone)."""
    from softnav.config import Config

    d = cfg.model_dump(mode="json")
    div = d["robot"]["divisions"]
    for key in REFINE[refine]:
        div[key] = div[key] * level
    d["solver"]["gravity_m_s2"] = gravity
    if fibre_modulus_mpa is not None:
        d["robot"]["wrapping"]["fibre_modulus_mpa"] = fibre_modulus_mpa
    return Config.model_validate(d)


def measure(cfg, quick: bool = False) -> dict:
    """The quantities of one mesh (see the module docstring); ``quick``: only the ones at
    [u_max/2, 0, 0] (the others NaN)."""
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, reset_to_rest
    from softnav.mesh.build import build_mesh

    t0 = time.perf_counter()
    mesh = build_mesh(cfg.robot)
    model = Model.build(mesh, cfg.robot, cfg.solver)
    n, umax = mesh.n_chambers, cfg.robot.u_max_kpa
    X = mesh.points[mesh.tip_nodes].mean(0)
    out = {"hexes": len(mesh.hexes), "dofs": int(model.ndof), "newton": 0}

    def run(newton, p, inc):
        res = newton.solve(np.asarray(p, float), increments=inc)
        if not res.converged:
            raise RuntimeError(f"not converged at {p}: {res.message}")
        out["newton"] += res.newton_iterations
        return res.pose

    reset_to_rest(model)
    nt = Newton(model)
    out["bend_5"] = run(nt, [5.0] + [0.0] * (n - 1), 2).bending_deg if not quick else float("nan")
    pose = run(nt, [umax / 2] + [0.0] * (n - 1), 6)
    out["bend_half"] = pose.bending_deg
    out["tip_half"] = float(np.linalg.norm(pose.position_mm - X))
    if quick:
        out.update(bend_max=float("nan"), elong_half=float("nan"), seconds=time.perf_counter() - t0)
        return out
    out["bend_max"] = run(nt, [umax] + [0.0] * (n - 1), 6).bending_deg
    reset_to_rest(model)
    nt = Newton(model)
    out["elong_half"] = float(run(nt, [umax / 2] * n, 4).position_mm[2] - X[2])
    out["seconds"] = time.perf_counter() - t0
    return out


QUANTITIES = ("bend_5", "bend_half", "bend_max", "tip_half", "elong_half")


def richardson(h, f):
    """Limit f0 and order p of f = f0 + C h^p through the last three (h, f) points."""
    h, f = np.asarray(h[-3:], float), np.asarray(f[-3:], float)
    d1, d2 = f[0] - f[1], f[1] - f[2]
    if d1 == 0 or d2 == 0 or np.sign(d1) != np.sign(d2):
        return float("nan"), float("nan")
    ratio = d1 / d2

    def g(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - ratio

    lo, hi = 0.05, 8.0
    if g(lo) * g(hi) > 0:
        return float("nan"), float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(lo) * g(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    C = d2 / (h[1] ** p - h[2] ** p)
    return float(f[2] - C * h[2] ** p), float(p)


def analyse(levels, rows) -> dict:
    h = [1.0 / s for s in levels]
    out = {}
    for q in QUANTITIES:
        f = [r[q] for r in rows]
        f0, p = richardson(h, f) if len(f) >= 3 else (float("nan"), float("nan"))
        err = [abs(v - f0) for v in f]
        rate = float("nan")
        if np.isfinite(f0) and all(e > 0 for e in err):
            rate = float(np.polyfit(np.log(h), np.log(err), 1)[0])
        out[q] = {
            "limit": f0,
            "order_3pt": p,
            "rate_fit": rate,
            "rel_err_pct": [100 * e / abs(f0) if np.isfinite(f0) else float("nan") for e in err],
        }
    return out


def load(name: str):
    from softnav.config import load_config

    path = ROOT / "configs" / f"{name}.yaml"
    return load_config(path if path.exists() else name)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="ci")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--refine", choices=sorted(REFINE), default="all")
    ap.add_argument("--fibre-modulus", type=float, default=None, help="override robot.wrapping.fibre_modulus_mpa")
    ap.add_argument("--quick", action="store_true", help="only the quantities at [u_max/2, 0, 0]")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    base = load(a.config)
    rows = []
    print(
        f"# {a.config}, refine {a.refine}, fibre modulus {a.fibre_modulus or 'config'}, gravity 0",
        flush=True,
    )
    print(
        "| level | hexes | dofs | bend 5 kPa (deg) | bend u_max/2 | bend u_max | |tip| at [u_max/2,0,0] (mm) "
        "| elongation at u_max/2 x N (mm) | Newton its | s |",
        flush=True,
    )
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for s in a.levels:
        r = measure(refined(base, s, a.refine, fibre_modulus_mpa=a.fibre_modulus), a.quick)
        rows.append(r)
        print(
            f"| {s} | {r['hexes']} | {r['dofs']} | {r['bend_5']:.4f} | {r['bend_half']:.3f} | {r['bend_max']:.3f} "
            f"| {r['tip_half']:.3f} | {r['elong_half']:.4f} | {r['newton']} | {r['seconds']:.0f} |",
            flush=True,
        )
    an = analyse(a.levels, rows)
    print("\n| quantity | Richardson limit | order (3 finest) | polyfit rate | error per level (%) |")
    print("|---|---|---|---|---|")
    for q, v in an.items():
        errs = ", ".join(f"{e:.2f}" for e in v["rel_err_pct"])
        print(f"| {q} | {v['limit']:.4f} | {v['order_3pt']:.2f} | {v['rate_fit']:.2f} | {errs} |")
    if a.json:
        print(
            json.dumps(
                {
                    "config": a.config,
                    "refine": a.refine,
                    "levels": a.levels,
                    "fibre_modulus_mpa": a.fibre_modulus,
                    "rows": rows,
                    "analysis": an,
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
