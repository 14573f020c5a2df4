"""Virtual camera at the robot tip (paper Sec. III.B, Fig. 3).

The camera frame L has its origin at the tip position ``p`` and the rotation
``R = [x_L y_L z_L]`` of :func:`softnav.geometry.frames.tip_frame`.  World
points ``x`` map to camera coordinates ``x_c = R^T (x - p)`` and to the
pinhole image ``y = f (x_c / z_c, y_c / z_c)``; with the default ``f = 1`` this
is the normalised image plane (the tangent of the view angle).  The pointing
point (the tip axis' hit on S) lies on ``z_L`` and projects to the image origin.
Points with ``z_c <= MIN_DEPTH_MM`` are behind (or at) the camera: they are
flagged and their image coordinates are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.geometry.cavity import as_points
from softnav.geometry.frames import tip_frame

#: Depth (mm) at or below which a point counts as behind the camera.
MIN_DEPTH_MM = 1e-9


def camera_coordinates(points: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """World points in the camera frame: ``R^T (x - origin)``.

    Parameters
    ----------
    points : (n, 3) float
    origin : (3,) float
    rotation : (3, 3) float
        Columns ``x_L, y_L, z_L``.

    Returns
    -------
    xc : (n, 3) float
    """
    return (points - origin) @ rotation


def pinhole(xc: np.ndarray, focal_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame points.

    Parameters
    ----------
    xc : (n, 3) float
    focal_mm : float

    Returns
    -------
    image : (n, 2) float
        ``f (x_c / z_c, y_c / z_c)``; NaN where not in front.
    in_front : (n,) bool
        ``z_c > MIN_DEPTH_MM``.
    """
    depth = xc[:, 2]
    in_front = depth > MIN_DEPTH_MM
    safe = np.where(in_front, depth, np.nan)
    return focal_mm * xc[:, :2] / safe[:, None], in_front


def project_points(
    points: np.ndarray, origin: np.ndarray, rotation: np.ndarray, focal_mm: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image of a camera at ``origin`` with frame ``rotation``.

    Parameters
    ----------
    points : (n, 3) float
    origin : (3,) float
    rotation : (3, 3) float
    focal_mm : float

    Returns
    -------
    image : (n, 2) float
    in_front : (n,) bool
    """
    return pinhole(camera_coordinates(points, origin, rotation), focal_mm)


@dataclass(frozen=True)
class VirtualCamera:
    """Pinhole camera at the tip.

    Attributes
    ----------
    origin : (3,) float
        Tip position (mm).
    rotation : (3, 3) float
        Columns ``x_L, y_L, z_L`` in world coordinates.
    focal_mm : float
        Focal length; 1 gives the normalised image plane.
    """

    origin: np.ndarray
    rotation: np.ndarray
    focal_mm: float = 1.0

    @classmethod
    def from_tip_pose(cls, tip_position: np.ndarray, tip_axis: np.ndarray, focal_mm: float = 1.0) -> "VirtualCamera":
        """Camera of a tip pose; raises ValueError at the 180 degree singularity."""
        origin = as_points(tip_position, "tip_position")
        if origin.shape[0] != 1:
            raise ValueError(f"tip_position must have shape (3,), got {np.shape(tip_position)}")
        if not np.isfinite(focal_mm) or focal_mm <= 0.0:
            raise ValueError(f"focal_mm must be finite and > 0, got {focal_mm!r}")
        return cls(origin=origin[0], rotation=tip_frame(tip_axis), focal_mm=float(focal_mm))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(image (n, 2), in_front (n,)) of world points; see :func:`project_points`."""
        return project_points(as_points(points), self.origin, self.rotation, self.focal_mm)
