"""The calibration sequence of ``softnav probe``: a space-filling design over the pressure
workspace, each point held until the tip pose settles (docs/probe.md).

Design (:func:`probe_sequence`)
-------------------------------
``probe.points`` points of a scrambled Sobol sequence (``scipy.stats.qmc.Sobol``, the
count rounded up to a power of two so the sequence keeps its balance), seeded by
``probe.seed``, scaled to [0, u_max]^N.
After every ``probe.return_every`` design points the sequence steps back towards zero,
to ``probe.return_fraction`` times the last point (phase ``return``): every chamber is
then approached from above, where the design points are approached from either side,
so the returns carry the hysteresis (for a play band h, a return sits up to h lower on
the pressure-pose curve than the same pressure reached from below). With
``probe.hysteresis_dip_kpa`` each return is followed by a dip of one chamber (in turn)
and a rise back to the return's pressure (phases ``dip``, ``rise``): the return and the
rise differ only in that chamber's approach direction, a pair that shows the band
without the model (softnav.calibrate.hysteresis).

Holding a point (:class:`ProbeRun`)
-----------------------------------
The command (host safety check :func:`softnav.control.safety.safe_command`: never outside
[0, u_max]) is sent once; then the tracker and the pump are read at ``probe.sample_hz``
(heartbeats keep the watchdog fed). The point is *settled* when, at least
``probe.min_hold_s`` after the command, the mean tracker position over the last
``probe.settle_window_s`` differs from the mean over the window before by less than
``probe.settle_tolerance_mm`` and the mean measured pressures by less than
``probe.settle_tolerance_kpa``; the recorded values are the means over the last window.
At ``probe.hold_max_s`` the point is recorded as not settled. Every reading passes the
host's tracker checks (:class:`softnav.control.monitor.TrackerMonitor`) that need no model:
a NaN, stale or jumping reading, a clock jump, frozen values stop the run (status
``aborted``, the log written).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from softnav.config import Config, Probe, pressure_ceiling_kpa
from softnav.control.monitor import TrackerMonitor
from softnav.control.safety import safe_command
from softnav.io import schema

log = logging.getLogger(__name__)

__all__ = ["ABORTED", "ProbeLog", "ProbeRun", "probe_design", "probe_sequence", "run_probe"]

#: run status of a probe that stopped early (Ctrl-C, a device fault, a refused reading)
ABORTED = "aborted"


def probe_design(n_chambers: int, u_max_kpa: float, p: Probe) -> np.ndarray:
    """The space-filling design (M, N) kPa in [0, u_max]^N (module docstring)."""
    from scipy.stats import qmc

    m = max(1, math.ceil(math.log2(p.points)))
    unit = qmc.Sobol(d=n_chambers, scramble=True, seed=p.seed).random_base2(m)
    return np.clip(unit * u_max_kpa, 0.0, u_max_kpa)


def probe_sequence(n_chambers: int, u_max_kpa: float, p: Probe) -> tuple[np.ndarray, list[str]]:
    """The held points in order, (K, N) kPa, and their phases ("design" / "return" /
    "dip" / "rise"; module docstring)."""
    design = probe_design(n_chambers, u_max_kpa, p)
    points, phases = [], []
    returns = 0
    for i, x in enumerate(design):
        points.append(x)
        phases.append("design")
        if p.return_every and (i + 1) % p.return_every == 0:
            y = np.clip(p.return_fraction * x, 0.0, u_max_kpa)
            points.append(y)
            phases.append("return")
            if p.hysteresis_dip_kpa > 0:
                points += list(dip_and_rise(y, returns, p.hysteresis_dip_kpa))
                phases += ["dip", "rise"]
            returns += 1
    return np.clip(np.array(points), 0.0, u_max_kpa), phases


def dip_and_rise(y: np.ndarray, count: int, dip_kpa: float) -> tuple[np.ndarray, np.ndarray]:
    """The hysteresis pair's two points after the return ``y`` (N,): chamber ``count mod N``
    (the fullest chamber if that one holds less than ``dip_kpa``) lowered by ``dip_kpa``,
    then ``y`` again, now reached from below in that chamber only."""
    k = count % len(y)
    if y[k] < dip_kpa:
        k = int(np.argmax(y))
    d = y.copy()
    d[k] = max(y[k] - dip_kpa, 0.0)
    return d, y.copy()


@dataclass
class ProbeLog:
    """Rows of /probe (one per held point) and /stream (every reading)."""

    n: int
    points: dict = field(default_factory=lambda: {k: [] for k in schema.PROBE_FIELDS})
    stream: dict = field(default_factory=lambda: {k: [] for k in schema.PROBE_STREAM_FIELDS})

    def reading(self, t: float, point: int, command, pressure, position, axis) -> None:
        """Append one tracker reading to /stream."""
        for key, value in zip(schema.PROBE_STREAM_FIELDS, (t, point, command, pressure, position, axis), strict=True):
            self.stream[key].append(value)

    def point(self, **row) -> None:
        """Append one held point's row to /probe."""
        for key in schema.PROBE_FIELDS:
            self.points[key].append(row[key])

    @staticmethod
    def _arrays(rows: dict, spec: dict, n: int) -> dict:
        out = {}
        for name, (dtype, trailing) in spec.items():
            shape = (len(rows[name]), *(n if d == "N" else int(d) for d in trailing))
            out[name] = np.array(rows[name], dtype=object if dtype == "str" else dtype).reshape(shape)
        return out

    def arrays(self) -> tuple[dict, dict]:
        """(/probe columns, /stream columns) as arrays."""
        return self._arrays(self.points, schema.PROBE_FIELDS, self.n), self._arrays(
            self.stream, schema.PROBE_STREAM_FIELDS, self.n
        )


@dataclass
class _Window:
    """Readings since the command of the point being held."""

    t: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    axis: list = field(default_factory=list)
    p: list = field(default_factory=list)
    true_p: list = field(default_factory=list)
    true_pos: list = field(default_factory=list)
    true_axis: list = field(default_factory=list)


class ProbeRun:
    """Holds the points of :func:`probe_sequence` over a pump and a tracker client.

    Parameters
    ----------
    cfg : Config
    pump, tracker
        Protocol clients (softnav.plant.clients) or anything with their methods.
    robot
        The simulated devices (``robot.pump.true_pressure()``, ``robot.tracker.true_pose()``)
        or None (a real robot: the ``true_*`` columns are NaN).
    clock, sleep : callable
        Host seconds and a sleep (a :class:`softnav.plant.direct.FakeClock` for fast runs).
    """

    def __init__(
        self,
        cfg: Config,
        pump,
        tracker,
        robot=None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.cfg, self.p = cfg, cfg.probe
        self.pump, self.tracker, self.robot = pump, tracker, robot
        self.clock, self.sleep = clock, sleep
        self.n = cfg.robot.geometry.n_chambers
        self.u_max = pressure_ceiling_kpa(cfg)  # u_max less the pressure sensors' tolerance
        self.u = np.zeros(self.n)
        self.log = ProbeLog(self.n)
        self.period = 1.0 / self.p.sample_hz
        self.heartbeat_s = cfg.plant.watchdog_s / 4.0
        # the tracker checks of track and teleop without the model (the probe runs before
        # there is a calibrated one): plausibility, clock, frozen values
        self.monitor = TrackerMonitor.from_config(cfg, None, self.period)
        self.t0 = self._last_sent = clock()
        # --publish-igtl (softnav.view.igtl_publish.IgtlPublisher): each fresh reading, never waits
        self.publisher = None

    def start(self) -> None:
        """Greet both devices, zero the pump's sensors (TARE), arm the pump and start the clock."""
        self.tracker.hello()  # first: a tracker of its own may take seconds to connect
        self.pump.hello()
        self.pump.tare(self.sleep)  # the sensors zeroed at atmosphere before the probe, as a lab does
        self.pump.arm()
        self.t0 = self._last_sent = self.clock()

    def send(self, u) -> np.ndarray:
        """The host-side safety check, then the setpoint."""
        command = safe_command(u, self.u_max, self.u)
        self.pump.set_pressure(command)
        self._last_sent = self.clock()
        self.u = command
        return command

    def hold(self, index: int, row: int, target, phase: str) -> bool:
        """Command ``target``, read until settled or ``hold_max_s``; log the point. True if settled."""
        p = self.p
        command = self.send(target)
        t_cmd = self.clock()
        w = _Window()
        settled, next_read = False, t_cmd
        while True:
            next_read += self.period
            self._wait(next_read)
            now = self.clock()
            self._read(w, row, command, now)
            held = now - t_cmd
            if held >= p.min_hold_s and held >= 2 * p.settle_window_s and self._settled(w, now):
                settled = True
                break
            if held >= p.hold_max_s:
                break
        self._record(w, index, phase, command, held, settled, self.clock())
        return settled

    def _wait(self, deadline: float) -> None:
        while True:
            now = self.clock()
            # the heartbeat first: when the readings take longer than a period (a loaded
            # host), the deadline has always passed and the watchdog must still be fed
            if now - self._last_sent >= self.heartbeat_s:
                self.pump.heartbeat()
                self._last_sent = now = self.clock()
            if now >= deadline - 1e-12:
                return
            self.sleep(min(deadline - now, self.heartbeat_s))

    def _read(self, w: _Window, row: int, command, now: float) -> None:
        pose = self.tracker.pose()
        state = self.pump.state()
        age = getattr(self.tracker, "age_s", None)  # a tracker source's clock map (softnav.plant.trackers)
        fresh = self.monitor.check(pose, state.measured_kpa, now, age(now) if age is not None else None)
        if not fresh:  # a repeated reading carries no new information
            return
        if self.publisher is not None:
            nan = np.full(3, np.nan)
            self.publisher.offer(now, pose.position_mm, pose.axis, nan, nan, state.measured_kpa)
        t = now - self.t0
        w.t.append(t)
        w.pos.append(np.asarray(pose.position_mm, float))
        w.axis.append(np.asarray(pose.axis, float))
        w.p.append(np.asarray(state.measured_kpa, float))
        if self.robot is not None:
            x, a = self.robot.tracker.true_pose()
            w.true_pos.append(np.asarray(x, float))
            w.true_axis.append(np.asarray(a, float))
            w.true_p.append(np.asarray(self.robot.pump.true_pressure(), float))
        self.log.reading(t, row, command, state.measured_kpa, pose.position_mm, pose.axis)

    def _settled(self, w: _Window, now: float) -> bool:
        t, win = np.asarray(w.t), self.p.settle_window_s
        now_t = now - self.t0
        last = t > now_t - win
        before = (t > now_t - 2 * win) & ~last
        if last.sum() < 2 or before.sum() < 2:
            return False
        pos, p = np.asarray(w.pos), np.asarray(w.p)
        drift = float(np.linalg.norm(pos[last].mean(0) - pos[before].mean(0)))
        dp = float(np.abs(p[last].mean(0) - p[before].mean(0)).max())
        return drift < self.p.settle_tolerance_mm and dp < self.p.settle_tolerance_kpa

    def _record(self, w: _Window, index: int, phase: str, command, held: float, settled: bool, now: float) -> None:
        t = np.asarray(w.t)
        last = t > (now - self.t0) - self.p.settle_window_s
        if last.sum() == 0:
            last = np.ones(len(t), bool)
        nan3, nann = np.full(3, np.nan), np.full(self.n, np.nan)

        def mean(rows, fallback):
            return np.asarray(rows)[last].mean(0) if len(rows) and last.any() else fallback

        pos = mean(w.pos, nan3)
        axis = mean(w.axis, nan3)
        true_axis = mean(w.true_axis, nan3)
        self.log.point(
            index=index,
            phase=phase,
            time_s=now - self.t0,
            settle_s=held,
            settled=int(settled),
            command_kpa=command,
            pressure_kpa=mean(w.p, nann),
            tip_position_mm=pos,
            tip_axis=axis / np.linalg.norm(axis) if np.all(np.isfinite(axis)) else axis,
            position_std_mm=float(np.sqrt(np.mean(np.sum((np.asarray(w.pos)[last] - pos) ** 2, axis=1))))
            if len(w.pos)
            else float("nan"),
            true_pressure_kpa=mean(w.true_p, nann),
            true_tip_position_mm=mean(w.true_pos, nan3),
            true_tip_axis=true_axis / np.linalg.norm(true_axis) if np.all(np.isfinite(true_axis)) else true_axis,
        )

    def vent(self) -> None:
        """Vent the pump at the end of the run (a failed vent is logged; the device watchdog vents)."""
        from softnav.plant.clients import DeviceError

        try:
            self.pump.vent()
        except DeviceError as exc:
            log.error("final vent not confirmed (%s); the device watchdog vents", exc)


def run_probe(run: ProbeRun, points: np.ndarray, phases: list[str], progress: bool) -> tuple[str, str]:
    """Hold every point; return (status, message). Ctrl-C, a device error or a refused
    tracker reading end the run with status :data:`ABORTED` (never escape it)."""
    from softnav.control.loop import PoseFault, _progress
    from softnav.plant.clients import DeviceError

    bar = _progress(progress, len(points), "probe")
    try:
        run.start()
        unsettled = 0
        for k, (x, phase) in enumerate(zip(points, phases)):
            unsettled += not run.hold(k, k, x, phase)
            bar.advance()
        return "completed", f"{len(points)} points held, {unsettled} not settled within the hold limit"
    except KeyboardInterrupt:
        return ABORTED, f"interrupted after {len(run.log.points['index'])} of {len(points)} points"
    except PoseFault as exc:
        return ABORTED, f"{exc.status}: {exc} after {len(run.log.points['index'])} of {len(points)} points"
    except DeviceError as exc:
        return ABORTED, f"device: {exc} after {len(run.log.points['index'])} of {len(points)} points"
    finally:
        bar.close()
