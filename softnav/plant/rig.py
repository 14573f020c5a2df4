"""The simulated rig: a pump and a tracker serving one plant, wired from the config."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from . import params
from .deviations import rig_plant, sensor_frame
from .framing import Clock
from .loads import loaded_plant
from .pump import PumpDevice
from .robot import RobotPlant
from .tracker import TrackerDevice

if TYPE_CHECKING:
    from softnav.config import Config

__all__ = ["make_devices"]


def make_devices(cfg: Config, plant: RobotPlant, clock: Clock = time.monotonic) -> tuple[PumpDevice, TrackerDevice]:
    """Pump and tracker devices serving ``plant`` with the parameters of ``cfg`` (:mod:`.params`).

    The tracker reads the pose at the *effective* pressures of a play hysteresis of
    band ``cfg.plant.hysteresis_kpa``, fed from the pump's true pressures each tick.
    With ``plant.deviations`` (:mod:`.deviations`) both serve ``plant`` on the rig's mount
    behind its compliant line, the pump's sensors carry their gain and offset and the
    tracker reports the coil in its own (registered) frame.
    """
    body = plant
    loaded = loaded_plant(cfg, body, clock)
    plant = rig_plant(cfg, loaded)
    dev = cfg.plant.deviations
    limits = params.pump_limits(cfg)
    pump = PumpDevice(limits.n_chambers, limits.u_max_kpa, plant, params.pump_params(cfg), clock=clock)
    tracker = TrackerDevice(
        plant,
        pump.true_pressure,
        params.tracker_params(cfg),
        clock=clock,
        hysteresis=params.hysteresis(cfg),
        sensor_frame=None if dev is None else sensor_frame(dev),
    )
    # the plant whose true loads the log records (a LoadedPlant, or a contact plant)
    tracker.load = loaded if hasattr(loaded, "tip_force_n") else None
    return pump, tracker
