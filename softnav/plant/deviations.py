"""The fabricated robot: how the simulated rig differs from its model (``plant.robot``,
``plant.deviations``; docs/probe.md "The fabricated robot" gives the magnitudes and
their sources).

The simulated robot is defined in absolute terms: ``plant.robot`` is its own robot
section (geometry, material law and constants, wrapping), so recalibrating the
controller's ``robot:`` leaves it where it is. On top of it, :class:`RigDeviations`
(``plant.deviations``) adds

* fabrication: per-chamber deviations of the chamber radius, wall thickness, centre
  position and wrap pitch, drawn with a seed (:func:`fabricated_chambers`) and added to
  ``plant.robot.geometry.chambers``: the truth robot is not N-fold symmetric, so its
  truth sweep solves every sector (:func:`sector_configs`, no symmetry copies);
* mounting: the base is rotated (``mount_tilt_deg``) and shifted (``mount_offset_mm``)
  against the frame the host and the cavity use; gravity acts on the body along the
  tilted direction (:func:`truth_config`) and the tip pose is carried into the host
  frame (:class:`RigPlant`);
* the EM tracker's registration (:class:`SensorFrame`): readings are of the sensor coil,
  ``coil_offset_mm`` beyond the tip face along the tip axis, in the tracker frame
  ``p_T = R p + t``;
* the pump side: line compliance (tubing walls, a trapped air bubble; :class:`RigPlant`)
  and each pressure sensor's gain and offset (:func:`sensor_calibration`, applied by
  :class:`softnav.plant.pump.PumpDevice`).

The host never sees any of this: it reads measured pressures and tracker poses; the
truth is logged only in the ``true_*`` datasets (from :meth:`TrackerDevice.true_pose`,
robot pose in the host frame, and :meth:`PumpDevice.true_pressure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .robot import RobotPlant, check_vector, interp_extrap

if TYPE_CHECKING:
    from softnav.config import Config, RigDeviations, Robot

__all__ = [
    "RigPlant",
    "SensorFrame",
    "fabricated_chambers",
    "line_volume",
    "rig_plant",
    "rotation",
    "sector_configs",
    "sensor_calibration",
    "sensor_frame",
    "truth_config",
    "truth_record",
    "truth_robot",
]

#: seed offsets of the independent draws of one ``plant.deviations.seed``
_FABRICATION, _SENSOR = 0, 1


def rotation(rotvec_deg) -> np.ndarray:
    """(3, 3) rotation matrix of a rotation vector (axis * angle) given in degrees."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvec_deg, dtype=float), degrees=True).as_matrix()


def fabricated_chambers(robot: Robot, dev: RigDeviations):
    """``robot.geometry.chambers`` plus the seeded fabrication draws of ``dev``: a tuple of
    one :class:`softnav.config.ChamberGeometry` per chamber. The chamber position deviation
    is drawn radially and tangentially (sd ``chamber_position_sd_mm`` each); the tangential
    one becomes ``angle_deg`` at the chamber's pitch radius."""
    from softnav.config import ChamberGeometry

    g = robot.geometry
    rng = np.random.default_rng([dev.seed, _FABRICATION])
    d = rng.normal(size=(g.n_chambers, 5))
    out = []
    for k in range(g.n_chambers):
        c = g.chamber(k)
        radial = c.radial_mm + dev.chamber_position_sd_mm * d[k, 2]
        tangential = dev.chamber_position_sd_mm * d[k, 3]
        out.append(
            ChamberGeometry(
                inner_radius_mm=c.inner_radius_mm + dev.chamber_radius_sd_mm * d[k, 0],
                wall_mm=c.wall_mm + dev.wall_sd_mm * d[k, 1],
                radial_mm=radial,
                angle_deg=c.angle_deg + math.degrees(tangential / (g.pitch_radius_mm + radial)),
                wrap_pitch_mm=c.wrap_pitch_mm + dev.wrap_pitch_sd_mm * d[k, 4],
            )
        )
    return tuple(out)


def truth_robot(cfg: Config) -> Robot:
    """The simulated robot's robot section: ``plant.robot`` with the fabrication draws of
    ``plant.deviations`` (validated again: a draw that breaks a wall is a ConfigError naming
    the chamber and the seed)."""
    from pydantic import ValidationError

    from softnav.config import Robot, format_errors
    from softnav.errors import ConfigError

    robot, dev = cfg.plant.robot, cfg.plant.deviations
    if robot is None:
        raise ValueError("truth_robot: the config has no plant.robot")
    if dev is None:
        return robot
    data = robot.model_dump()
    data["geometry"]["chambers"] = [c.model_dump() for c in fabricated_chambers(robot, dev)]
    try:
        return Robot.model_validate(data)
    except ValidationError as err:
        msg = format_errors("plant.robot", err)
        raise ConfigError(f"plant.deviations (seed {dev.seed}): the drawn chambers are not buildable: {msg}") from None


def truth_config(cfg: Config) -> Config:
    """The config of the absolute simulated robot's truth sweep: ``robot`` = :func:`truth_robot`,
    gravity along the tilted mount (``R_mount^T g``: the body sees gravity in its own frame),
    no symmetry copies, and, if ``plant.points_per_axis`` is set, a uniform grid of that
    many levels over [0, u_max] whatever levels the model's sweep solves (its graded
    ``sweep.levels_kpa`` are the model's table's, and the truth's common-mode layers need a
    uniform grid: :func:`common_layers`)."""
    robot = truth_robot(cfg)
    solver = cfg.solver
    if cfg.plant.deviations is not None:
        g = rotation(cfg.plant.deviations.mount_tilt_deg).T @ np.asarray(solver.gravity_direction, float)
        solver = solver.model_copy(update={"gravity_direction": tuple(float(x) for x in g)})
    # the truth's layers are plant.common_levels; the model's sweep.common_levels is not the truth's
    sweep: dict[str, object] = {"symmetry_copies": False, "common_levels": None}
    if cfg.plant.points_per_axis is not None:
        sweep.update(points_per_axis=cfg.plant.points_per_axis, levels_kpa=None, upper_kpa=None)
    return cfg.model_copy(update={"robot": robot, "solver": solver, "sweep": cfg.sweep.model_copy(update=sweep)})


def sector_configs(cfg: Config, common_levels: int | None = None) -> list[Config]:
    """One sweep config per sector (chambers k, k+1) of a truth config whose robot is not
    N-fold symmetric: every sector solved, none copied (N = 2: the one grid). A config with
    ``sweep.symmetry_copies`` (a symmetric model with ``sweep.common_levels``) keeps its one
    swept sector per layer, the engine's copies filling the others (a common pressure c 1
    is invariant under the rotations and the mirror).

    With ``common_levels`` L (``plant.common_levels`` or ``sweep.common_levels``, N >= 3)
    every sector is also solved on the layers c_j 1 + [0, u_max - c_j]^2, c_j = u_max j /
    (L - 1) for j = 1 .. L - 2, each with about the grid spacing of the first layer
    (:func:`common_layers`)."""
    n = cfg.robot.geometry.n_chambers
    if n == 2:
        sectors = [(0, 1)]
    elif cfg.sweep.symmetry_copies:
        c0, c1 = cfg.sweep.chambers
        sectors = [(int(c0), int(c1))]
    else:
        sectors = [(k, (k + 1) % n) for k in range(n)]
    layers = [{}] if common_levels is None or n < 3 else common_layers(cfg, common_levels)
    # each part is a plain grid (its layer's common_kpa and extent), no layers of its own
    return [
        cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"chambers": s, "common_levels": None, **layer})})
        for layer in layers
        for s in sectors
    ]


def common_layers(cfg: Config, levels: int) -> list[dict]:
    """The sweep-section updates of the common-mode layers (see :func:`sector_configs`):
    layer j's grid spans [0, u_max - c_j] with round((n - 1) (u_max - c_j) / u_max) + 1
    points per axis (n = ``sweep.points_per_axis``, at least 3), so the spacing stays about
    that of the first layer. The top point u_max 1 is no layer (a single state)."""
    umax, n = cfg.robot.u_max_kpa, cfg.sweep.points_per_axis
    if cfg.sweep.levels_kpa is not None or cfg.sweep.upper_kpa is not None:
        from softnav.errors import ConfigError

        raise ConfigError("plant.common_levels: needs a uniform truth grid (no sweep.levels_kpa or sweep.upper_kpa)")
    out: list[dict] = [{}]
    for j in range(1, levels - 1):
        c = umax * j / (levels - 1)
        upper = umax - c
        # at least 3 x 3 points: the plant's sector interpolant needs 6
        pts = max(3, math.floor((n - 1) * upper / umax + 0.5) + 1)
        out.append({"common_kpa": c, "upper_kpa": upper, "points_per_axis": pts})
    return out


def line_volume(p: np.ndarray, dev: RigDeviations) -> np.ndarray:
    """Volume (n,) mm^3 the pump displaces into the line (not the chamber) at gauge pressures
    ``p`` (n,) kPa: the tubing walls, ``C p``, and the trapped air bubble compressed
    isothermally (Boyle: V0 p_atm = V (p_atm + p)), ``V0 p / (p_atm + p)``."""
    p = np.asarray(p, dtype=float)
    air = dev.trapped_air_mm3 * p / (dev.atmosphere_kpa + p)
    return dev.tubing_compliance_mm3_per_kpa * p + air


#: points of the table on which :class:`RigPlant` inverts its P-V relation
RIG_PV_POINTS = 8001


@dataclass
class RigPlant:
    """The robot as the devices see it: a truth plant (its own frame) on a tilted, shifted
    mount, behind a compliant line. Implements :class:`RobotPlant`.

    ``tip_pose`` is the host (cavity) frame pose ``R_m x + t_m``, ``R_m a``;
    ``volume_from_pressure`` is the pump's displaced volume, chamber plus line
    (:func:`line_volume`), exact; ``pressure_from_volume`` inverts it on a table of
    :data:`RIG_PV_POINTS` pressures over [-0.25 U, 1.5 U] (U the body's ``upper_kpa``,
    default 100 kPa; piecewise linear, linear extrapolation beyond): the relation is
    strictly increasing, and the table's error is below 1e-6 kPa for the defaults.
    """

    body: RobotPlant
    dev: RigDeviations

    def __post_init__(self) -> None:
        self.n_chambers = int(self.body.n_chambers)
        self._R = rotation(self.dev.mount_tilt_deg)
        self._t = np.asarray(self.dev.mount_offset_mm, dtype=float)
        upper = float(getattr(self.body, "upper_kpa", 100.0))
        self._p = np.linspace(-0.25 * upper, 1.5 * upper, RIG_PV_POINTS)
        self._v = np.array([self.volume_from_pressure(np.full(self.n_chambers, x)) for x in self._p]).T
        if np.any(np.diff(self._v, axis=1) <= 0):
            raise ValueError("RigPlant: the chamber + line volume is not strictly increasing with pressure")

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose at ``p`` (N,) kPa in the rig's frame: the body's pose moved by the mounting."""
        x, a = self.body.tip_pose(p)
        return self._R @ x + self._t, self._R @ a

    def prefetch(self, p: np.ndarray) -> None:
        """Forwarded to a body with a state of its own (the rom plant); else nothing."""
        ahead = getattr(self.body, "prefetch", None)
        if ahead is not None:
            ahead(p)

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Chamber volumes (N,) mm3 at ``p`` (N,) kPa: the body's plus the supply lines'."""
        p = check_vector(p, self.n_chambers, "p")
        return np.asarray(self.body.volume_from_pressure(p), dtype=float) + line_volume(p, self.dev)

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Pressures (N,) kPa at volumes ``v`` (N,) mm3, inverting :meth:`volume_from_pressure`."""
        v = check_vector(v, self.n_chambers, "v")
        return np.array([interp_extrap(x, vk, self._p) for x, vk in zip(v, self._v)])


@dataclass(frozen=True)
class SensorFrame:
    """What the EM tracker reports for a tip pose in the host frame: the coil position
    ``x + c a`` and the axis ``a``, in the tracker frame ``p_T = R p + t``."""

    rotation: np.ndarray
    translation_mm: np.ndarray
    coil_offset_mm: float

    def __call__(self, position: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The coil's (position mm, axis) in the tracker frame from the tip's in the robot frame."""
        coil = np.asarray(position, float) + self.coil_offset_mm * np.asarray(axis, float)
        return self.rotation @ coil + self.translation_mm, self.rotation @ np.asarray(axis, float)


def sensor_frame(dev: RigDeviations) -> SensorFrame:
    """The tracker's :class:`SensorFrame` from ``plant.deviations``."""
    return SensorFrame(
        rotation(dev.registration_rotation_deg),
        np.asarray(dev.registration_translation_mm, dtype=float),
        float(dev.coil_offset_mm),
    )


def sensor_calibration(dev: RigDeviations, n_chambers: int) -> tuple[np.ndarray, np.ndarray]:
    """(gain (n,), offset (n,) kPa) of the pump's pressure sensors: reading = gain p + offset,
    gain = 1 + N(0, sensor_gain_sd), offset = N(0, sensor_offset_sd_kpa), seeded."""
    rng = np.random.default_rng([dev.seed, _SENSOR])
    d = rng.normal(size=(2, n_chambers))
    return 1.0 + dev.sensor_gain_sd * d[0], dev.sensor_offset_sd_kpa * d[1]


def rig_plant(cfg: Config, body: RobotPlant) -> RobotPlant:
    """The plant the devices serve: ``body`` on the rig of ``plant.deviations`` (itself if None)."""
    dev = cfg.plant.deviations
    return body if dev is None else RigPlant(body, dev)


def truth_record(cfg: Config) -> dict:
    """The simulated rig's true deviations (JSON-able), for logs of a simulated run: the
    chambers drawn, mount, registration (tracker from host frame) and the composite
    tracker-from-robot-base transform a calibration recovers, coil offset, sensor gains, and
    the body's play band ``hysteresis_kpa``."""
    dev = cfg.plant.deviations
    out: dict = {"plant_robot": cfg.plant.robot is not None, "deviations": dev is not None}
    out["hysteresis_kpa"] = float(cfg.plant.hysteresis_kpa)  # the body's play band (full width)
    if cfg.plant.robot is not None:
        out["robot"] = truth_robot(cfg).model_dump(mode="json")
    if dev is None:
        return out
    Rm, tm = rotation(dev.mount_tilt_deg), np.asarray(dev.mount_offset_mm, float)
    sf = sensor_frame(dev)
    gain, offset = sensor_calibration(dev, cfg.robot.geometry.n_chambers)
    out.update(
        mount={"rotation": Rm.tolist(), "translation_mm": tm.tolist()},
        registration={"rotation": sf.rotation.tolist(), "translation_mm": sf.translation_mm.tolist()},
        tracker_from_robot={
            "rotation": (sf.rotation @ Rm).tolist(),
            "translation_mm": (sf.rotation @ tm + sf.translation_mm).tolist(),
        },
        coil_offset_mm=sf.coil_offset_mm,
        sensor_gain=gain.tolist(),
        sensor_offset_kpa=offset.tolist(),
    )
    return out
