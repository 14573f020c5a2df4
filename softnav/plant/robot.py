"""The robot's physics as the simulated devices see it: the :class:`RobotPlant` protocol.

A plant gives the chamber pressure-volume relation (the pump is under volumetric
control) and the tip pose as a function of the chamber pressures. Implementations:
:class:`LinearPlant` here (a small analytic stand-in for tests),
:class:`~softnav.plant.fem_plant.FemPlant` (the interpolant of a truth FEM sweep).
:class:`~softnav.plant.rom_plant.RomPlant` (the plant's own reduced model; it also has
an optional ``prefetch(p)`` the tracker's tick hands the body pressures to).
Between the pressures and the body sits the optional
:class:`~softnav.plant.hysteresis.PlayHysteresis`; :mod:`softnav.plant.synthetic`
makes constant-curvature sweeps for the FEM plant without the FEM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .protocol import MAX_CHAMBERS

__all__ = ["LinearPlant", "RobotPlant", "check_vector", "constant_curvature_tip"]


@runtime_checkable
class RobotPlant(Protocol):
    """The physics a simulated device needs from a robot model."""

    #: the chambers n of the pressure vectors
    n_chambers: int

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Displaced volume (n,) mm^3 that holds chamber pressures ``p`` (n,) kPa."""
        ...

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Chamber pressures (n,) kPa for displaced volumes ``v`` (n,) mm^3."""
        ...

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) for chamber pressures ``p`` (n,) kPa."""
        ...


def check_vector(x, n: int, name: str) -> np.ndarray:
    """``x`` as an (n,) float array; ValueError naming ``name`` if its shape differs."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


def constant_curvature_tip(bend_rad: float, phi_rad: float, length_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip of a constant-curvature arc from the origin along +z.

    Parameters
    ----------
    bend_rad : float
        Total bending angle of the arc.
    phi_rad : float
        Direction of the bending plane about z.
    length_mm : float
        Arc length.

    Returns
    -------
    position : (3,) float
    axis : (3,) float
        Unit tangent at the tip.
    """
    half = 0.5 * bend_rad
    # (1 - cos t) / t and sin t / t, both regular at t = 0
    lateral = length_mm * math.sin(half) * (math.sin(half) / half if half else 0.0)
    along = length_mm * (math.sin(bend_rad) / bend_rad if bend_rad else 1.0)
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    position = np.array([lateral * c, lateral * s, along])
    axis = np.array([math.sin(bend_rad) * c, math.sin(bend_rad) * s, math.cos(bend_rad)])
    return position, axis


@dataclass(frozen=True)
class LinearPlant:
    """Analytic plant for tests: linear chamber compliance, constant-curvature bending.

    Chamber ``i`` sits at angle ``2 pi i / n`` around the axis; inflating it bends the
    tip away from it by ``bend_rad_per_kpa`` per kPa of imbalance, and the mean
    pressure lengthens the arm by ``elongation_per_kpa``.
    """

    n_chambers: int = 3
    compliance_mm3_per_kpa: float = 2.0
    length_mm: float = 60.0
    bend_rad_per_kpa: float = 0.02
    elongation_per_kpa: float = 0.001

    def __post_init__(self) -> None:
        if not 1 <= self.n_chambers <= MAX_CHAMBERS:
            raise ValueError(f"n_chambers must be in [1, {MAX_CHAMBERS}], got {self.n_chambers}")
        for name in ("compliance_mm3_per_kpa", "length_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Chamber volume changes (N,) mm3 at ``p`` (N,) kPa."""
        return self.compliance_mm3_per_kpa * check_vector(p, self.n_chambers, "p")

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Pressures (N,) kPa at volume changes ``v`` (N,) mm3."""
        return check_vector(v, self.n_chambers, "v") / self.compliance_mm3_per_kpa

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip position mm, unit tip axis) of the constant-curvature arc at ``p`` (N,) kPa."""
        p = check_vector(p, self.n_chambers, "p")
        angles = 2.0 * np.pi * np.arange(self.n_chambers) / self.n_chambers
        push = -np.array([p @ np.cos(angles), p @ np.sin(angles)])  # away from inflated side
        bend = self.bend_rad_per_kpa * float(np.hypot(*push))
        phi = float(np.arctan2(push[1], push[0]))
        length = self.length_mm * (1.0 + self.elongation_per_kpa * float(p.mean()))
        return constant_curvature_tip(bend, phi, length)


def interp_extrap(x: float, xs: np.ndarray, ys: np.ndarray) -> float:
    """Piecewise-linear interpolation on the table, linear extrapolation at both ends."""
    if x < xs[0]:
        return float(ys[0] + (x - xs[0]) * (ys[1] - ys[0]) / (xs[1] - xs[0]))
    if x > xs[-1]:
        return float(ys[-1] + (x - xs[-1]) * (ys[-1] - ys[-2]) / (xs[-1] - xs[-2]))
    return float(np.interp(x, xs, ys))
