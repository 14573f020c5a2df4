"""Host-side registration of the EM tracker to the robot base (pure).

A tracker reports its sensor coil in its own frame: x_tracker = R (x + c a) + t, where x is
the tip (the centre of the tip face, robot base frame), a the tip axis, c the coil's offset
along it, R = exp([w]_x) the rotation vector w and t the translation of the registration
(the convention of :mod:`softnav.calibrate.rigid` and of the simulated tracker,
:mod:`softnav.plant.deviations`).

The frames. The cavity and the path are known in the lab's frame, the tracker's (the lab
registers the patient, or the phantom, to its tracker; what is left of that registration
is an error no probe of the robot can see). The robot's base sits somewhere in it: R, t is
where, and what ``softnav calibrate`` fits. So the host carries the *model* into the
tracker frame, not the readings into the base frame: ``lookup`` casts the calibrated
model's tip rays (:meth:`Registration.model_to_lab`) onto the cavity, and the readings the
controller sees are the tracker's with only the coil offset taken off
(:meth:`Registration.reading`: x = x_tracker - c a). Carrying the readings into the base
frame instead would put the path in the base frame, and the base's mounting error onto the
cavity (measured on ci_fabricated: true closed-loop RMS 4.8 mm that way, against 2.6 mm for
the uncalibrated model; docs/calibration.md).

The values are the config's ``calibrate.registration_rotation_deg``,
``calibrate.registration_translation_mm`` and ``calibrate.coil_offset_mm``: zero (the
identity) in a config that was never calibrated, the fitted ones in the
``calibrated.yaml`` that ``softnav calibrate`` writes. ``softnav probe`` records raw
tracker readings (the calibration fits this map).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from softnav.calibrate.rigid import rotation

__all__ = ["Registration"]


@dataclass(frozen=True)
class Registration:
    """R (3, 3), t (3,) mm, coil offset c mm: x_tracker = R (x + c a) + t."""

    R: np.ndarray
    t: np.ndarray
    coil_mm: float

    @classmethod
    def from_config(cls, cfg) -> "Registration":
        """The registration of the ``calibrate`` section (rotation in deg, translation and coil offset in mm)."""
        c = cfg.calibrate
        w = np.radians(np.asarray(c.registration_rotation_deg, float))
        return cls(rotation(w), np.asarray(c.registration_translation_mm, float), float(c.coil_offset_mm))

    @property
    def is_identity(self) -> bool:
        """True when readings need no change at all (no rotation, translation or coil offset)."""
        return bool(np.array_equal(self.R, np.eye(3)) and not np.any(self.t) and self.coil_mm == 0.0)

    def to_robot(self, x_tracker: np.ndarray, a_tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip position mm, unit tip axis) in the robot base frame from a tracker reading."""
        a = self.R.T @ np.asarray(a_tracker, float)
        x = self.R.T @ (np.asarray(x_tracker, float) - self.t) - self.coil_mm * a
        return x, a

    @property
    def is_rigid_identity(self) -> bool:
        """True when the frames coincide (a coil offset may remain)."""
        return bool(np.array_equal(self.R, np.eye(3)) and not np.any(self.t))

    def reading(self, pose):
        """A tracker reading (any dataclass with ``position_mm`` and ``axis``, e.g. the
        protocol's ``Pose``) as the tip's pose in the tracker (lab) frame: the coil offset
        taken off along the measured axis; the reading itself when the offset is zero."""
        if self.coil_mm == 0.0:
            return pose
        a = np.asarray(pose.axis, float)
        return dataclasses.replace(pose, position_mm=np.asarray(pose.position_mm, float) - self.coil_mm * a)

    def model_to_lab(self, samples: dict) -> dict:
        """The model's samples (``tip_position_mm``, ``tip_axis`` (M, 3) and, if present,
        ``dpos_du``, ``daxis_du`` (M, 3, N); robot base frame) in the tracker frame:
        x -> R x + t, a -> R a, d/du -> R d/du. A copy; the samples themselves when R, t
        are the identity."""
        if self.is_rigid_identity:
            return samples
        out = dict(samples)
        out["tip_position_mm"] = np.asarray(samples["tip_position_mm"], float) @ self.R.T + self.t
        out["tip_axis"] = np.asarray(samples["tip_axis"], float) @ self.R.T
        for key in ("dpos_du", "daxis_du"):
            if samples.get(key) is not None:
                out[key] = np.einsum("ij,mjn->min", self.R, np.asarray(samples[key], float))
        for key in ("dpos_df", "daxis_df"):  # a compliance: R C R^T (the force in the tracker frame too)
            if samples.get(key) is not None:
                out[key] = np.einsum("ij,mjk,lk->mil", self.R, np.asarray(samples[key], float), self.R)
        return out

    def to_tracker(self, x: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of :meth:`to_robot`: what the tracker reports for the tip (x, a)."""
        a = np.asarray(a, float)
        return self.R @ (np.asarray(x, float) + self.coil_mm * a) + self.t, self.R @ a
