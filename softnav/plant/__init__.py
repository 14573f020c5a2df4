"""The simulated robot and its link, one module per thing modelled.

The robot's physics: ``robot`` (the :class:`RobotPlant` protocol, :class:`LinearPlant`),
``fem_plant`` (the truth-sweep interpolant and P-V relation, ``plant_config``),
``hysteresis`` (play operator), ``synthetic`` (PCC sweeps for tests), ``loads`` (a tip force
through the truth sweep's compliance), ``contact_plant`` (the plant's own FEM against the
cavity wall, ``plant.contact``).
The devices on the line: ``framing`` (request handling both share), ``pump`` (the pump
firmware: arming, setpoint check, watchdog, fault latch), ``tracker`` (EM tracker with
noise); ``params`` builds their parameters from the config, ``rig`` wires both to a plant.
The line, top to bottom: ``clients`` (host) -> ``link`` (bytes) -> ``server`` (device
side loop) -> the devices -> ``protocol`` (pure encode/decode). See ``docs/protocol.md``.
"""

from .clients import (
    DeviceBusyError,
    DeviceError,
    DeviceRefusedError,
    DeviceResetError,
    LinkError,
    PumpClient,
    TrackerClient,
)
from .fem_plant import FemPlant, plant_config
from .framing import Device, Event
from .hysteresis import PlayHysteresis
from .link import FdLink, Link, PtyPair, open_link
from .params import pump_params, tracker_params
from .protocol import (
    PROTOCOL_VERSION,
    PUMP_ADDRESS,
    TRACKER_ADDRESS,
    DeviceKind,
    ErrorCode,
    FaultCode,
    Frame,
    FrameParser,
    MsgId,
    ProtocolError,
    crc16_modbus,
    decode_frame,
    encode_frame,
)
from .pump import PumpDevice, PumpHistory, PumpParams
from .rig import make_devices
from .robot import LinearPlant, RobotPlant
from .server import DeviceServer, serve_port, serve_pty
from .tracker import TrackerDevice, TrackerParams

__all__ = [
    "PROTOCOL_VERSION",
    "PUMP_ADDRESS",
    "TRACKER_ADDRESS",
    "Device",
    "DeviceBusyError",
    "DeviceError",
    "DeviceKind",
    "DeviceRefusedError",
    "DeviceResetError",
    "DeviceServer",
    "ErrorCode",
    "Event",
    "FaultCode",
    "FdLink",
    "FemPlant",
    "Frame",
    "FrameParser",
    "LinearPlant",
    "Link",
    "LinkError",
    "MsgId",
    "PlayHysteresis",
    "ProtocolError",
    "PtyPair",
    "PumpClient",
    "PumpDevice",
    "PumpHistory",
    "PumpParams",
    "RobotPlant",
    "TrackerClient",
    "TrackerDevice",
    "TrackerParams",
    "crc16_modbus",
    "decode_frame",
    "encode_frame",
    "make_devices",
    "open_link",
    "plant_config",
    "pump_params",
    "serve_port",
    "serve_pty",
    "tracker_params",
]
