"""The one place where the simulated devices' parameter objects are built from the config.

The parameter dataclasses of the devices (:class:`~softnav.plant.pump.PumpParams`,
:class:`~softnav.plant.tracker.TrackerParams`) hold no default for anything the
config sets: the validated :class:`softnav.config.Config` is the only source of those
values, read here and nowhere else.

Config keys read: ``plant.watchdog_s``, ``plant.trip_factor``,
``plant.max_piston_rate_mm3_s``, ``plant.sensor_noise_kpa``, ``plant.slew_kpa_s``,
``plant.pv_tolerance_kpa``, ``plant.seed``, the sensor calibration of
``plant.deviations`` (pump); ``plant.position_noise_mm``,
``plant.axis_noise_deg``, ``plant.tracker_timeout_s``, ``plant.seed`` + 1 (tracker);
``plant.hysteresis_kpa``, ``robot.geometry.n_chambers`` (hysteresis);
``robot.u_max_kpa``, ``robot.geometry.n_chambers`` (pump limits).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .deviations import sensor_calibration
from .hysteresis import PlayHysteresis
from .pump import PumpParams
from .tracker import TrackerParams

if TYPE_CHECKING:
    from softnav.config import Config

__all__ = ["PumpLimits", "hysteresis", "pump_limits", "pump_params", "tracker_params"]


@dataclass(frozen=True)
class PumpLimits:
    """What the pump firmware is flashed with besides its parameters.

    Attributes
    ----------
    n_chambers : int
    u_max_kpa : float
        Largest setpoint the device accepts.
    """

    n_chambers: int
    u_max_kpa: float


def pump_params(cfg: Config) -> PumpParams:
    """PumpParams from ``cfg.plant``."""
    p = cfg.plant
    gain = offset = None
    if p.deviations is not None:
        g, o = sensor_calibration(p.deviations, cfg.robot.geometry.n_chambers)
        gain, offset = tuple(float(x) for x in g), tuple(float(x) for x in o)
    return PumpParams(
        sensor_gain=gain,
        sensor_offset_kpa=offset,
        watchdog_s=p.watchdog_s,
        trip_factor=p.trip_factor,
        max_piston_rate_mm3_s=p.max_piston_rate_mm3_s,
        sensor_noise_kpa=p.sensor_noise_kpa,
        slew_kpa_s=p.slew_kpa_s,
        pv_tolerance_kpa=p.pv_tolerance_kpa,
        seed=p.seed,
        sensor_tolerance_kpa=p.sensor_tolerance_kpa or 0.0,
    )


def pump_limits(cfg: Config) -> PumpLimits:
    """Chamber count and setpoint limit of the pump, from ``cfg.robot``."""
    return PumpLimits(n_chambers=cfg.robot.geometry.n_chambers, u_max_kpa=cfg.robot.u_max_kpa)


def tracker_params(cfg: Config) -> TrackerParams:
    """TrackerParams from ``cfg.plant``; the tracker's noise is seeded by ``plant.seed + 1``."""
    p = cfg.plant
    return TrackerParams(
        position_noise_mm=p.position_noise_mm,
        axis_noise_deg=p.axis_noise_deg,
        session_timeout_s=p.tracker_timeout_s,
        seed=p.seed + 1,
    )


def hysteresis(cfg: Config) -> PlayHysteresis:
    """A fresh play hysteresis of band ``cfg.plant.hysteresis_kpa`` on every chamber."""
    return PlayHysteresis(cfg.robot.geometry.n_chambers, cfg.plant.hysteresis_kpa)
