"""Single-chamber pressure continuation: bending against pressure until Newton first fails
(under pressure control, the limit point), upright and hanging.

    python studies/limit_point.py configs/paper.yaml [--max 200] [--step 2]

Prints one line per pressure (bending, Newton iterations) and where the continuation stops.
Warm-started Newton (softnav.fem.solve.Newton) from the previous converged state.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from softnav.config import load_config
from softnav.fem.model import Model
from softnav.fem.solve import Newton
from softnav.mesh.build import build_mesh


def continuation(cfg, gravity_direction, p_max: float, step: float) -> list[tuple[float, float, int]]:
    solver = cfg.solver.model_copy(update={"gravity_direction": gravity_direction})
    model = Model.build(build_mesh(cfg.robot), cfg.robot, solver)
    newton = Newton(model)
    rows: list[tuple[float, float, int]] = []
    for p in np.arange(step, p_max + 1e-9, step):
        res = newton.solve(np.array([p] + [0.0] * (cfg.robot.geometry.n_chambers - 1)))
        if not res.converged:
            print(f"  Newton fails at {p:.1f} kPa ({res.message})")
            break
        rows.append((float(p), float(res.pose.bending_deg), int(res.newton_iterations)))
        print(f"  {p:6.1f} kPa: bending {res.pose.bending_deg:6.1f} deg ({res.newton_iterations} it)", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--max", type=float, default=200.0, help="largest pressure, kPa")
    ap.add_argument("--step", type=float, default=2.0, help="pressure step, kPa")
    ap.add_argument("--hanging", action="store_true", help="also the robot hanging (gravity +z)")
    args = ap.parse_args()
    cfg = load_config(args.config)
    cases = [("upright", (0.0, 0.0, -1.0))] + ([("hanging", (0.0, 0.0, 1.0))] if args.hanging else [])
    for name, g in cases:
        t0 = time.perf_counter()
        print(f"{cfg.name}, {name}:")
        rows = continuation(cfg, g, args.max, args.step)
        p, b, _ = rows[-1]
        print(
            f"{name}: last converged {p:.1f} kPa ({b:.1f} deg), u_max {cfg.robot.u_max_kpa} kPa "
            f"= {100 * cfg.robot.u_max_kpa / p:.0f} % of it ({time.perf_counter() - t0:.0f} s)"
        )


if __name__ == "__main__":
    main()
