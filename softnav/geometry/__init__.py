"""Pure geometry: cavity surfaces, ray intersection, tip frames, trajectories."""

from softnav.geometry.cavity import Cavity, MeshCavity, RayHits, Sphere, cavity_from_config
from softnav.geometry.frames import minimal_rotation, tip_frame, tip_frames
from softnav.geometry.trajectory import (
    figure_eight,
    helix,
    load_csv,
    polyline_on_surface,
    reachable_mask,
    resample_by_arc_length,
)

__all__ = [
    "Cavity",
    "MeshCavity",
    "RayHits",
    "Sphere",
    "cavity_from_config",
    "figure_eight",
    "helix",
    "load_csv",
    "minimal_rotation",
    "polyline_on_surface",
    "reachable_mask",
    "resample_by_arc_length",
    "tip_frame",
    "tip_frames",
]
