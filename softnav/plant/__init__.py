"""The simulated robot and its link: protocol (pure), devices, transport, clients.

Layers, top to bottom: ``clients`` (host) -> ``link`` (bytes) -> ``server``
(device side loop) -> ``device`` (state machines) -> ``protocol`` (pure
encode/decode). See ``docs/protocol.md``. The physics behind the devices:
``fem_plant`` (the truth-sweep interpolant, P-V relation, ``plant_config``,
``make_devices``), ``hysteresis`` (play operator), ``synthetic`` (PCC sweeps for tests).
"""

from .clients import (
    DeviceError,
    DeviceRefusedError,
    DeviceResetError,
    LinkError,
    PumpClient,
    TrackerClient,
)
from .device import (
    Device,
    Event,
    LinearPlant,
    PumpDevice,
    PumpHistory,
    PumpParams,
    RobotPlant,
    TrackerDevice,
    TrackerParams,
)
from .fem_plant import FemPlant, make_devices, plant_config
from .hysteresis import PlayHysteresis
from .link import FdLink, Link, PtyPair, open_link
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
from .server import DeviceServer, serve_port, serve_pty

__all__ = [
    "DeviceError", "DeviceRefusedError", "DeviceResetError", "LinkError", "PumpClient",
    "TrackerClient", "Device", "Event", "LinearPlant", "PumpDevice", "PumpHistory", "PumpParams",
    "RobotPlant", "TrackerDevice", "TrackerParams", "FdLink", "Link", "PtyPair", "open_link",
    "PROTOCOL_VERSION", "PUMP_ADDRESS", "TRACKER_ADDRESS", "DeviceKind", "ErrorCode", "FaultCode",
    "Frame", "FrameParser", "MsgId", "ProtocolError", "crc16_modbus", "decode_frame",
    "encode_frame", "DeviceServer", "serve_port", "serve_pty", "FemPlant", "make_devices",
    "plant_config", "PlayHysteresis",
]
