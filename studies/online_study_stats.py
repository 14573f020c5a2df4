"""The live models' run statistics of a study's variants (the ``online`` study).

    python studies/online_study_stats.py [results/studies/online]

For each variant folder's track.h5: the online Jacobian's per-step reduced solves
(``online_*``), the fem_async baseline's update rate and solve time (``fem_async_*``), the
rom plant's solves and first-order carries (``plant_rom_*``), the simulated device's tick
statistics (``device_*``) and the control loop's overruns (events), as written by
``softnav track`` (docs/schema.md). Prints a markdown table; the last line is one JSON
list of the rows. docs/rom.md quotes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

COLUMNS = (
    ("online_solve_median_ms", "online solve median ms"),
    ("online_solve_p95_ms", "p95"),
    ("online_solve_max_ms", "max"),
    ("online_mean_iterations", "Newton its"),
    ("online_fresh_fraction", "steps served their own solve"),
    ("online_wait_max_ms", "step wait max ms"),
    ("online_stale_lag_mean_kpa", "stale lag mean kPa"),
    ("fem_async_rate_hz", "fem_async Hz"),
    ("fem_async_mean_solve_s", "fem_async solve s"),
    ("fem_async_mean_lag_kpa", "fem_async lag kPa"),
    ("plant_rom_solves", "plant solves"),
    ("plant_rom_solve_median_ms", "plant solve median ms"),
    ("plant_rom_solve_max_ms", "plant solve max ms"),
    ("plant_rom_carried", "readings carried"),
    ("plant_rom_carry_max_kpa", "carry max kPa"),
    ("device_ticks", "device ticks"),
    ("device_max_tick_gap_s", "max tick gap ms"),
    ("overruns", "loop overruns"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", type=Path, nargs="?", default=Path("results/studies/online"))
    args = ap.parse_args()

    from softnav.io import schema

    rows = []
    for variant in sorted(p for p in args.folder.iterdir() if (p / "track.h5").exists()):
        data = schema.read_track(variant / "track.h5")
        attrs = dict(data.attrs, overruns=int(sum(k == "overrun" for k in data.events["kind"])))
        row = {"variant": variant.name}
        for key, _ in COLUMNS:
            v = attrs.get(key)
            row[key] = None if v is None else float(v) * (1e3 if key == "device_max_tick_gap_s" else 1.0)
        rows.append(row)
    print("| variant | " + " | ".join(label for _, label in COLUMNS) + " |")
    print("|" + "---|" * (len(COLUMNS) + 1))
    for r in rows:
        cells = ["" if r[k] is None else (f"{r[k]:.0f}" if r[k] >= 100 else f"{r[k]:.3g}") for k, _ in COLUMNS]
        print(f"| {r['variant']} | " + " | ".join(cells) + " |")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
