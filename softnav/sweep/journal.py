"""The sweep journal: one atomically renamed ``pNNNNN.npz`` per finished point.

Shared by the parent (resume, assembly) and the workers (which write their points as
they finish, so a kill loses only the points in flight). Workers on other machines
need the output folder on a shared filesystem.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from softnav.errors import InputError

RESULT_KEYS = (
    "tip_position_mm",
    "tip_axis",
    "tip_rotation",
    "bending_deg",
    "steering_deg",
    "dpos_du",
    "daxis_du",
    "chamber_volume_mm3",
)
#: written when the solve gave them (the tip compliance: a sweep of softnav >= the loads)
OPTIONAL_KEYS = ("dpos_df", "daxis_df")
STATE_KEYS = ("u", "dU", "pressure_kpa")  # the model's state is its displacement alone


class Journal:
    """The per-point results of a sweep as one ``.npz`` each, next to the output (``<output>.parts``)
    or in ``directory``: what a resumed sweep reuses."""

    def __init__(self, output: Path | None = None, directory: str | Path | None = None):
        if directory is not None:
            self.dir = Path(directory)
        elif output is not None:
            self.dir = output.with_name(output.name + ".parts")
        else:
            raise TypeError("Journal needs output or directory")

    def path(self, index: int) -> Path:
        """The entry file of point ``index``."""
        return self.dir / f"p{index:05d}.npz"

    def write(self, result: dict) -> None:
        """Write one point's result atomically (temporary file, fsync, rename)."""
        arrays: dict[str, np.ndarray | np.generic] = {"converged": np.bool_(result["converged"])}
        for k in ("newton_iterations", "residual", "solve_seconds", "pressure_kpa"):
            arrays[k] = np.asarray(result[k])
        arrays["attempts"] = np.asarray(result.get("attempts", 1))
        if result["converged"]:
            for k in RESULT_KEYS:
                arrays[k] = np.asarray(result[k])
            arrays.update({k: np.asarray(result[k]) for k in OPTIONAL_KEYS if result.get(k) is not None})
            for k in STATE_KEYS:
                arrays["state." + k] = np.asarray(result["state"][k])
            if "displacement_mm" in result:
                arrays["displacement_mm"] = result["displacement_mm"]
        final = self.path(result["index"])
        tmp = final.with_name(f".{final.stem}.tmp-{os.getpid()}.npz")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub also matches **kwds to allow_pickle: bool
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)

    def read(self, index: int) -> dict:
        """The stored result of point ``index``; a damaged entry raises InputError."""
        try:
            with np.load(self.path(index)) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{self.path(index)}: damaged journal entry ({exc}); rerun with --restart") from None
        d["converged"] = bool(d["converged"])
        return d

    def state(self, index: int) -> dict | None:
        """The model state of point ``index`` (a continuation's start), None if it did not converge."""
        d = self.read(index)
        if not d["converged"]:
            return None
        return {k: d["state." + k] for k in STATE_KEYS}

    def done(self) -> set[int]:
        """Indices of the points with an entry."""
        if not self.dir.exists():
            return set()
        return {int(p.stem[1:]) for p in self.dir.glob("p*.npz")}
