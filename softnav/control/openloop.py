"""Feedforward (open-loop) tracking: the controller acts on the model's pose, never the tracker's.

``softnav track --open-loop`` runs the same loop (:class:`softnav.control.loop.ClosedLoop`:
schedule, safety check, pose checks, log), but the controller's feedback is the pose the
controller's own model predicts at the pressures it commands (:class:`ModelPose`). The
loop is closed around the model: each step moves the command towards the pressures the
model says reach the next target (the reference feedforward plus the gain on the model's
own remaining error), so the robot receives the model's inverse along the path and the
tracker only records what it did. The error is then the model's error (plus the rig's
registration, sensor and hysteresis errors): the cleanest measure of model fidelity
(issue 13, the paper's "FEM in a feedforward control").

The model's forward map is the table's interpolant (``table.pose_map``,
:class:`softnav.lookup.interp.PoseMap`, the one the simulated robot, the analytic
Jacobian and ``softnav solve --table`` use) of the sweep's samples and FEM sensitivities:
per sector the bicubic Hermite patch of the samples and their exact sensitivities, and
across the common mode (every chamber pressurised) the cubic Hermite between the sweep's
common-mode layers (``sweep.common_levels``), or the first-order rule
``x(r) + min(u) dx/dm(r)`` of a table without layers (the figures below were measured
with a cubic RBF per sector in place of the Hermite patch). The first version blended
first-order Taylor steps from the 4 nearest samples of ``u - min(u)``, i.e. the
first-order rule on the two-chamber grids. Measured on the ci pipeline's calibrated model
at the commands of its open-loop run (direct FEM solves of that model, pointing on the
cavity): that map was 1.98 mm RMS off the model it stands for, the RBF of the same grid
without layers 2.09 mm, with 5 layers 0.58 mm, and the open-loop run with every rig error
but the model's switched off went from 1.84
to 0.72 mm (docs/calibration.md, "The open-loop floor").

Hysteresis (``calibrate.hysteresis_kpa``, the calibration's fitted band): the body
follows the play operator of the chamber pressure (:mod:`softnav.plant.hysteresis`), so
the command is the model's pressure passed through the play operator's inverse
(:class:`InversePlay`): past the target by the half band in the direction of motion.
"""

from __future__ import annotations

import math

import numpy as np

from softnav.lookup.table import SampleTable

__all__ = ["InversePlay", "ModelPose"]


class ModelPose:
    """The controller's model: tip pose (3,), axis (3,) at pressures ``u`` (N,) (module docstring).

    Parameters
    ----------
    table : SampleTable
        Must hold sensitivities (``dpos_du``, ``daxis_du``).
    """

    def __init__(self, table: SampleTable) -> None:
        if not table.has_sensitivities:
            raise ValueError("open-loop tracking needs a table with sensitivities (dpos_du, daxis_du)")
        if table.pose_map is None:
            raise ValueError("open-loop tracking needs a table of a sweep's layout (>= 6 samples per sector)")
        self.table = table
        self.map = table.pose_map

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip position mm, unit tip axis) of the model at ``u`` (N,) kPa."""
        return self.map.tip_pose(np.asarray(u, dtype=float))


class InversePlay:
    """The inverse of the play operator of half-band ``r`` (n chambers): the pressure ``p``
    whose play output is the wanted effective pressure ``q``.

    The play operator (:func:`softnav.plant.hysteresis.play`) moves its output only while
    the input pushes it, staying ``r`` behind: rising, ``q = p - r``; falling, ``q = p + r``.
    So ``p = q + r s`` with ``s`` the sign of the last motion of ``q`` (per chamber, kept
    while ``q`` holds; it starts at +1, the first motion from a vented body being up): at a
    reversal the command jumps by the full band ``2 r``. ``play(q_prev, inverse(q), r) = q``
    exactly whenever the play's state is the last ``q`` (the composition test in
    tests/unit/test_hysteresis_inverse.py). A ``p`` below 0 cannot be commanded: a falling
    ``q < r`` is left at the pump's 0 (the body then stays at ``min(q_prev, r)``).
    """

    def __init__(self, n_chambers: int, band_kpa: float) -> None:
        if not (math.isfinite(band_kpa) and band_kpa >= 0):
            raise ValueError(f"band_kpa must be finite and >= 0, got {band_kpa}")
        self.half_band = 0.5 * float(band_kpa)
        self._q = np.zeros(int(n_chambers))
        self._s = np.ones(int(n_chambers))

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """The pressures (n,) kPa to command for the effective pressures ``q`` (n,)."""
        q = np.asarray(q, dtype=float)
        if q.shape != self._q.shape:
            raise ValueError(f"q must have shape {self._q.shape}, got {q.shape}")
        step = q - self._q
        self._s = np.where(step > 0, 1.0, np.where(step < 0, -1.0, self._s))
        self._q = q.copy()
        return q + self.half_band * self._s
