"""The rom plant along a logged run: warm solve times and the error of its first-order carry.

    python studies/rom_plant_carry.py CONFIG TRUTH_ROM.h5 TRACK.h5 [--steps 400] [--spans 1,4,16]

Replays the measured chamber pressures of a track.h5 (one row per control step) through the
plant's reduced model (``RomPlant``, blocking: the solves in this process, timed): a warm
solve at each step's pressures, and before it the pose the real-time plant would have
served there while that solve was in flight, the previous state carried by its exact
sensitivities. Prints the solve times (median, p95, max ms, against the device tick), the
carry error (mm, deg) against the carry distance (kPa) and, as the last line, one JSON
object. docs/rom.md quotes it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("truth_rom", type=Path)
    ap.add_argument("track", type=Path)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument(
        "--spans",
        type=lambda t: [int(x) for x in t.split(",")],
        default=[1],
        help="carries over these step counts, comma separated (1: to the next step's pressures)",
    )
    args = ap.parse_args()

    from softnav.config import load_config
    from softnav.io import schema
    from softnav.plant.fem_plant import plant_config
    from softnav.plant.robot import LinearPlant
    from softnav.plant.rom_plant import RomPlant

    cfg = load_config(args.config)  # with displacements, as the reduced models are built from
    cfg = plant_config(cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"store_displacements": True})}))
    plant = RomPlant.from_file(cfg, args.truth_rom, LinearPlant(), tolerance_kpa=0.0, blocking=True)
    u_max = cfg.robot.u_max_kpa
    P = np.clip(np.asarray(schema.read_track(args.track).steps["pressure_kpa"], float), 0.0, u_max)[: args.steps]
    dist, pos_err, ax_err = [], [], []
    states = []  # every step's solved state, for the carries over several steps
    for u in P:
        states.append(plant._state)
        plant.tip_pose(u)
    states.append(plant._state)
    # a carry from the state solved at step k to the pressures of step k + span: span 1 is
    # a reading while the next solve is in flight; longer spans are the live runs' carries
    # while a slow solve (a new box, Newton cycling) is in flight (up to 6-8 kPa measured)
    for span in args.spans:
        for k in range(len(P) - span + 1):
            at, pos, axis, dpos, daxis = states[k]
            _, s_pos, s_axis, _, _ = states[k + span]  # solved at P[k + span - 1]
            du = P[k + span - 1] - at
            carried = pos + dpos @ du
            a = axis + daxis @ du
            a /= np.linalg.norm(a)
            dist.append(float(np.max(np.abs(du))))
            pos_err.append(float(np.linalg.norm(carried - s_pos)))
            ax_err.append(math.degrees(math.acos(min(1.0, float(a @ s_axis)))))
    st = plant.stats()
    d, e, ea = np.array(dist), np.array(pos_err), np.array(ax_err)
    print(
        f"{st['solves']} warm solves: median {st['solve_median_ms']:.2f} ms, p95 {st['solve_p95_ms']:.2f} ms, "
        f"max {st['solve_max_ms']:.2f} ms (device tick 2 ms); failures {st['failures']}"
    )
    out = {"solves": st["solves"], "solve_median_ms": st["solve_median_ms"], "solve_p95_ms": st["solve_p95_ms"],
           "solve_max_ms": st["solve_max_ms"], "carry": []}  # fmt: skip
    for lo, hi in ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, math.inf)):
        m = (d > lo) & (d <= hi)
        if not m.any():
            continue
        row = {"du_kpa": [lo, hi], "n": int(m.sum()), "pos_max_mm": float(e[m].max()),
               "pos_median_mm": float(np.median(e[m])), "axis_max_deg": float(ea[m].max())}  # fmt: skip
        out["carry"].append(row)
        print(
            f"carry {lo:g}-{hi:g} kPa ({row['n']} steps): position error median {row['pos_median_mm']:.4f} mm, "
            f"max {row['pos_max_mm']:.4f} mm; axis max {row['axis_max_deg']:.4f} deg"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
