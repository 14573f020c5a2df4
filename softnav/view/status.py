"""The operator's status strip: the pump armed or vented, a latched fault, the chambers at the
pressure ceiling, the tracker's state; from a run's log at a time, or from the live loop.

Pure data: :func:`run_state` reads the event table of a track.h5 / teleop.h5
(``/events``: ``time_s``, ``device``, ``kind``, ``detail``, softnav.io.schema) up to a
time and the step row in force then; :meth:`RunState.pieces` is the strip's text, one
piece per field with its level (``ok``, ``off``, ``warn``, ``alarm``) that the frame
(softnav.view.render) and the live teleop window (softnav.control.teleop.LiveWindow) colour.

The events read (docs/view.md):

* armed: the pump's ``arm``, the host's ``start``; vented: the pump's or the host's
  ``vent`` (the host logs it after an acknowledged VENT); ``vent_failed``: the host's vent
  was not confirmed (the device watchdog vents);
* a latched fault: the pump's ``alarm`` (detail ``NAME: ...``), or, from a device whose
  events are not in the log (``--port``), the host's ``stop`` detail ``pump fault NAME``;
  cleared by the pump's ``reset`` or the host's ``reset_fault``;
* the tracker: a host event named by a check of :data:`softnav.control.monitor.POSE_FAULTS`
  (the reading refused, the run stopped), else the step's status ``pose_repeated`` (a
  reading that is not new: stale, the command held), else ok.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from softnav.control.loop import POSE_REPEATED
from softnav.control.monitor import POSE_FAULTS

__all__ = [
    "LEVEL_COLOURS",
    "SATURATION_TOLERANCE_KPA",
    "RunState",
    "event_table",
    "is_simulated",
    "log_state",
    "run_state",
    "saturated_chambers",
]

#: a command within this of the ceiling is at the ceiling (the host clips to it exactly)
SATURATION_TOLERANCE_KPA = 1e-3
#: RGB of each level of a strip piece (white text on it)
LEVEL_COLOURS = {"ok": "#1e8449", "off": "#6c7a89", "warn": "#d35400", "alarm": "#c0392b"}

_ARMS = {("pump", "arm"), ("host", "start")}
_VENTS = {("pump", "vent"), ("host", "vent")}
_RESETS = {("pump", "reset"), ("host", "reset_fault")}
_STOP_FAULT = re.compile(r"pump fault ([A-Z][A-Z_]*)")


@dataclass(frozen=True)
class RunState:
    """What the operator sees at one time.

    Attributes
    ----------
    pump : str
        ``"not armed"`` (before the first arm), ``"armed"``, ``"vented"`` or
        ``"vent not confirmed"``.
    fault : str
        The latched fault's name (``OVERPRESSURE``, ...), ``""`` for none.
    saturated : tuple of int
        The chambers (0-based) commanded at the ceiling.
    ceiling_kpa : float
        The highest pressure the host commands (softnav.config.pressure_ceiling_kpa).
    tracker : str
        ``"ok"``, ``"stale"`` (a repeated reading: the command held) or ``"refused"``.
    check : str
        The check that refused the tracker (one of POSE_FAULTS), ``""`` otherwise.
    """

    pump: str = "not armed"
    fault: str = ""
    saturated: tuple[int, ...] = ()
    ceiling_kpa: float = float("inf")
    tracker: str = "ok"
    check: str = ""

    def pieces(self) -> list[tuple[str, str]]:
        """The strip: (text, level) for the pump, the fault, the ceiling and the tracker."""
        pump_level = {"armed": "ok", "vented": "off", "not armed": "off"}.get(self.pump, "alarm")
        ceiling = f"{self.ceiling_kpa:.1f} kPa" if np.isfinite(self.ceiling_kpa) else "u_max"
        if self.saturated:
            sat = (f"at ceiling {ceiling}: chamber {', '.join(str(c) for c in self.saturated)}", "warn")
        else:
            sat = (f"below ceiling {ceiling}", "ok")
        if self.tracker == "refused":
            what = "error supervisor stop" if self.check == "tracking_error" else "tracker refused"
            tracker = (f"{what}: {self.check}", "alarm")
        elif self.tracker == "stale":
            tracker = ("tracker stale (reading repeated)", "warn")
        else:
            tracker = ("tracker ok", "ok")
        return [
            (self.pump.upper(), pump_level),
            (f"fault {self.fault}" if self.fault else "no fault", "alarm" if self.fault else "ok"),
            sat,
            tracker,
        ]

    def text(self) -> str:
        """The strip as one line (logs, tests)."""
        return " | ".join(t for t, _ in self.pieces())


def saturated_chambers(command_kpa, ceiling_kpa: float) -> tuple[int, ...]:
    """The chambers whose command ``command_kpa`` (N,) kPa is at ``ceiling_kpa`` (within
    :data:`SATURATION_TOLERANCE_KPA`); none for a non-finite ceiling."""
    u = np.asarray(command_kpa, float).reshape(-1)
    if not np.isfinite(ceiling_kpa):
        return ()
    return tuple(int(c) for c in np.flatnonzero(u >= ceiling_kpa - SATURATION_TOLERANCE_KPA))


def event_table(rows: Sequence[tuple]) -> dict:
    """``(time_s, device, kind, detail)`` rows (the live loop's host events) as the columns
    of ``/events``."""
    cols = list(zip(*rows)) if rows else [(), (), (), ()]
    return {
        "time_s": np.asarray(cols[0], float),
        "device": np.asarray(cols[1], object),
        "kind": np.asarray(cols[2], object),
        "detail": np.asarray(cols[3], object),
    }


def run_state(
    events: Mapping,
    time_s: float,
    command_kpa=None,
    ceiling_kpa: float = float("inf"),
    step_status: str = "ok",
) -> RunState:
    """The state at ``time_s`` (s since the start) from the ``events`` columns up to then,
    the command in force ``command_kpa`` (N,) kPa (None: none yet) and the step's status.

    The events are taken in time order; the later of an arm and a vent wins, a reset clears
    the fault, the first refused check stands."""
    t = np.asarray(events["time_s"], float)
    order = np.argsort(t, kind="stable")
    pump, fault, check = "not armed", "", ""
    for i in order:
        if not t[i] <= time_s:
            break
        dev, kind, detail = str(events["device"][i]), str(events["kind"][i]), str(events["detail"][i])
        if (dev, kind) in _ARMS:
            pump = "armed"
        elif (dev, kind) in _VENTS:
            pump = "vented"
        elif dev == "host" and kind == "vent_failed":
            pump = "vent not confirmed"
        elif (dev, kind) in _RESETS:
            fault = ""
        elif dev == "pump" and kind == "alarm" and not fault:
            fault = detail.split(":", 1)[0].strip()
        elif dev == "host" and kind in POSE_FAULTS and not check:
            check = kind
        if dev == "host" and kind == "stop" and not fault:
            m = _STOP_FAULT.search(detail)
            if m and m.group(1) != "NONE":
                fault = m.group(1)
    tracker = "refused" if check else "stale" if step_status == POSE_REPEATED else "ok"
    sat = () if command_kpa is None else saturated_chambers(command_kpa, ceiling_kpa)
    return RunState(pump, fault, sat, float(ceiling_kpa), tracker, check)


def log_state(steps: Mapping, events: Mapping, time_s: float, ceiling_kpa: float = float("inf")) -> RunState:
    """The state at ``time_s`` of a logged run: the events up to then and the last step row
    at or before it (``steps``: the ``/track`` columns; before the first row, no command)."""
    t = np.asarray(steps["time_s"], float)
    k = int(np.searchsorted(t, time_s, side="right")) - 1
    if k < 0:
        return run_state(events, time_s, None, ceiling_kpa)
    return run_state(events, time_s, steps["command_kpa"][k], ceiling_kpa, str(steps["status"][k]))


def is_simulated(attrs: Mapping) -> bool:
    """Whether a log's robot was the simulated one (its true pose recorded): the attribute
    ``simulated`` where the file has one, else a ``link`` named ``simulated ...``
    (softnav.stages.track, softnav.stages.teleop)."""
    if "simulated" in attrs:
        return bool(attrs["simulated"])
    return str(attrs.get("link", "")).startswith("simulated")
