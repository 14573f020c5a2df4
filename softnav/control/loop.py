"""The closed loop of the paper's experiment: one pump and one tracker client, a controller,
a reference path on the cavity surface S, and the log of every step.

One step ``k`` of the loop (row ``k`` of the log):

1. wait for ``t_k = k / rate_hz`` (sending heartbeats while waiting);
2. read the tracker pose and the pump state; the pointing point is the tracker
   ray intersected with S; ``error_k = |pointing_k - ref_k|``;
3. the controller steps from the last command towards ``ref_{k+1}``;
4. the command passes the host-side safety check (:func:`softnav.control.safety.safe_command`:
   a real check, never an ``assert``) and is sent; the setpoint also feeds the pump's
   watchdog, so a frozen loop trips it.

Before step 2 uses a reading, the host checks it (:class:`softnav.control.monitor.TrackerMonitor`):
a non-finite pose or timestamp stops the loop with status ``bad_pose``; no new tracker
timestamp for ``track.stale_periods`` periods, ``stale_pose`` (a repeated reading before
that holds the command, step status ``pose_repeated``); a tip faster than the robot can
move between two readings, ``pose_jump``; a tracker clock running apart from the host's,
``clock_jump``; readings frozen below the tracker's noise, ``tracker_frozen``; a reading
too far from the model's pose at the measured pressures, ``innovation``, or drifting away
from it, ``innovation_drift``; after step 3, a pointing error that stays above
``track.max_error_mm``, ``tracking_error``. The stop is the safe state of every other
abort: vented, the log written. A path that starts away from where the robot points is reached first
by a lead-in (:meth:`ClosedLoop.plan`), its steps logged with status ``approach``.

The loop never opens a port: it is handed clients (softnav.plant.clients) that speak the
protocol over whatever link the caller opened. Device errors end the loop with a status
("fault", "device_reset", "link_error"), never escape it; see docs/track.md.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnav.config import Config, pressure_ceiling_kpa
from softnav.control.controller import Controller
from softnav.control.monitor import POSE_FAULTS, PoseChecks, PoseFault, TrackerMonitor
from softnav.control.pose_filter import PoseFilter
from softnav.control.registration import Registration
from softnav.control.safety import safe_command
from softnav.io import schema

log = logging.getLogger(__name__)

__all__ = [
    "APPROACH",
    "POSE_FAULTS",
    "ClosedLoop",
    "PoseChecks",
    "PoseFault",
    "TrackLog",
    "device_events",
    "run_steps",
    "summarise",
    "tracking_mask",
    "unreachable_points",
]

#: step status of the approach phase (left out of the statistics)
APPROACH = "approach"
#: step status of a repeated tracker reading (the command holds)
POSE_REPEATED = "pose_repeated"
#: a reading's age below this (s) is taken as none (the pose filter predicts nothing back)
AGE_RESOLUTION_S = 1e-6


@dataclass
class TrackLog:
    """Rows of the track log, appended step by step."""

    n: int
    rows: dict = field(default_factory=lambda: {name: [] for name in schema.TRACK_FIELDS})
    host_events: list = field(default_factory=list)
    #: TRACK_LOAD_FIELDS columns of a run with loads (:meth:`loads`; empty otherwise)
    load_rows: dict = field(default_factory=dict)

    def loads(self, **row) -> None:
        """Append this step's TRACK_LOAD_FIELDS values (the ones the run logs)."""
        for name, value in row.items():
            self.load_rows.setdefault(name, []).append(value)

    def add(self, **row) -> None:
        """Append one row of every TRACK_FIELDS column."""
        for name in schema.TRACK_FIELDS:
            self.rows[name].append(row[name])

    def step(self, t: float, target, pointing, true_pointing, pose, state, command, **control) -> None:
        """One row: the errors of the measured and the true pointing against ``target``, the
        pose and pressures read, the command sent, and the controller's ``control`` fields
        (status, qp_status, n_neighbours, fov_deg, jacobian_cond, step_seconds)."""
        self.add(
            time_s=t,
            target_mm=target,
            pointing_mm=pointing,
            error_mm=float(np.linalg.norm(pointing - target)),
            true_pointing_mm=true_pointing,
            true_error_mm=float(np.linalg.norm(true_pointing - target)),
            tip_position_mm=pose.position_mm,
            tip_axis=pose.axis,
            pressure_kpa=state.measured_kpa,
            command_kpa=command,
            **control,
        )

    def event(self, t: float, kind: str, detail: str = "") -> None:
        """Record a host event at ``t`` (s since the start)."""
        self.host_events.append((t, "host", kind, detail))

    def steps(self) -> dict:
        """The rows as TRACK_FIELDS arrays, (steps, ...) each."""
        out = {}
        for name, (dtype, trailing) in schema.TRACK_FIELDS.items():
            shape = (len(self.rows[name]), *(self.n if d == "N" else int(d) for d in trailing))
            out[name] = np.array(self.rows[name], dtype=object if dtype == "str" else dtype).reshape(shape)
        for name, values in self.load_rows.items():
            dtype, trailing = schema.TRACK_LOAD_FIELDS[name]
            out[name] = np.array(values, dtype=dtype).reshape(len(values), *trailing)
        return out


def device_events(log_: TrackLog, robot, t0: float) -> dict:
    """The event table of a run: the host's events and the devices' (simulated robot), times in s
    since ``t0``, sorted by time."""
    rows = list(log_.host_events)
    if robot is not None:
        for name, device in (("pump", robot.pump), ("tracker", robot.tracker)):
            rows += [(e.t - t0, name, e.kind, e.detail) for e in device.events()]
    rows.sort(key=lambda r: r[0])
    cols = list(zip(*rows)) if rows else [(), (), (), ()]
    return {
        "time_s": np.array(cols[0], dtype=float),
        "device": np.array(cols[1], dtype=object),
        "kind": np.array(cols[2], dtype=object),
        "detail": np.array(cols[3], dtype=object),
    }


# -------------------------------------------------------------------------- loop


class ClosedLoop:
    """The control loop over one pump and one tracker client.

    Parameters
    ----------
    cfg, controller, cavity
    ref : (R, 3) float
        The path on S.
    pump, tracker
        Protocol clients (``hello``, ``arm``, ``vent``, ``set_pressure``, ``heartbeat``,
        ``state``; ``hello``, ``pose``).
    robot
        The simulated devices (true pose, events) or None.
    log_ : TrackLog
    clock : callable
        Monotonic seconds (a fake clock for replays); the loop sleeps only when
        ``cfg.track.realtime``.
    publisher : optional
        ``offer(t_host, tip_position, tip_axis, target, pointing, pressures)`` once per step
        (``--publish-igtl``: :class:`softnav.view.igtl_publish.IgtlPublisher`, which never
        waits).

    Notes
    -----
    A tracker source of :mod:`softnav.plant.trackers` also gives each reading's age
    (``age_s(now)``, on the host clock): the monitor refuses a reading older than
    ``track.clock_tolerance_s``, and the pose filter is predicted to the pressures
    measured when it was taken before it is corrected with it.
    """

    def __init__(
        self,
        cfg: Config,
        controller: Controller,
        cavity,
        ref: np.ndarray,
        pump,
        tracker,
        robot,
        log_: TrackLog,
        clock: Callable[[], float] = time.monotonic,
        reset_fault: str | None = None,
        feedback: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
        sleep: Callable[[float], None] | None = None,
        precompensate: Callable[[np.ndarray], np.ndarray] | None = None,
        publisher=None,
    ) -> None:
        self.cfg, self.controller, self.cavity = cfg, controller, cavity
        # --publish-igtl (softnav.view.igtl_publish.IgtlPublisher): offer(...) once per step, never waits
        self.publisher = publisher
        # one clock: the age (s, host clock) of each reading used, from the source's clock
        # map (softnav.plant.trackers); NaN for a source without one
        self.pose_age_s = float("nan")
        self.ages: list[float] = []
        self._pressures: list[tuple[float, np.ndarray]] = []  # (host time, measured kPa) of the last two reads
        # open loop (softnav.control.openloop): the controller acts on feedback(u), the
        # model's pose at the command, instead of the tracker's (still read, checked, logged)
        self.feedback = feedback
        # open loop: the model's pressure -> the pressure sent (the inverse play of the
        # fitted hysteresis band, softnav.control.openloop.InversePlay); None: sent as is
        self.precompensate = precompensate
        # a sleep of a fake clock (softnav.plant.direct.FakeClock): the loop then keeps its
        # schedule in fake time whatever track.realtime says (waiting costs nothing)
        self.sleep = sleep if sleep is not None else time.sleep
        self._keeps_time = cfg.track.realtime or sleep is not None
        self.reset_fault = reset_fault  # a latched fault the operator names (never cleared on its own)
        self.ref = self.targets = np.asarray(ref, dtype=float)
        self.pump, self.tracker, self.robot, self.log = pump, tracker, robot, log_
        self.clock = clock
        self.u_max = pressure_ceiling_kpa(cfg)  # u_max less the pressure sensors' tolerance
        self.dt = 1.0 / cfg.track.rate_hz
        self.heartbeat_s = cfg.plant.watchdog_s / 4.0
        self.u = np.zeros(cfg.robot.geometry.n_chambers)
        self.t0 = self._next = clock()
        self._last_sent = self.t0
        self.overruns = 0
        self.n_approach = 0
        self.monitor = TrackerMonitor.from_config(cfg, TrackerMonitor.table_model(controller.table))
        self.registration = Registration.from_config(cfg)
        self.filter: PoseFilter | None = None
        if cfg.track.pose_filter == "complementary" and cfg.track.pose_filter_gain < 1.0:
            self.filter = PoseFilter(
                controller.table, cfg.track.pose_filter_gain, self.u_max, controller.params.sensitivity_k
            )
        self._first: tuple | None = None  # the reading plan() made, used by step 0
        self.estimator = self._load_estimator(cfg, controller)
        self._t_estimate: float | None = None
        self._estimate: Any = None  # the estimator's last ForceEstimate (softnav.control.load_estimate)
        self._load_row: dict = {}  # the step's estimate columns (TRACK_LOAD_FIELDS), logged after the step
        self._wall: Any = None  # the step's detected contact (a load_estimate.WallLimit) or None

    def _load_estimator(self, cfg: Config, controller: Controller):
        """controller.load_estimation: the tip force's Kalman filter on the table's model, its
        measurement sigmas the calibrated tracker noise (calibrate.position_sigma_mm,
        axis_sigma_deg), its body pressure through the calibrated play band
        (calibrate.hysteresis_kpa); the monitor's forward map becomes the pose under the estimate."""
        if not cfg.controller.load_estimation:
            return None
        from softnav.control.load_estimate import LoadedModelPose, LoadEstimator
        from softnav.control.openloop import ModelPose

        free = ModelPose(controller.table)
        sig_x, sig_n = cfg.calibrate.position_sigma_mm, math.radians(cfg.calibrate.axis_sigma_deg)
        band = cfg.calibrate.hysteresis_kpa
        est = LoadEstimator(free, controller.table, sig_x, sig_n, controller.params.sensitivity_k, band)
        if self.monitor.model is not None:
            self.monitor.model = LoadedModelPose(free, est)
        if self.feedback is not None:  # open loop: the controller acts on the pose under the load
            self.feedback = LoadedModelPose(self.feedback, est)
        return est

    def _estimate_loads(self, t: float, pose, state, fresh: bool):
        """Update the force estimate with the step's reading (when fresh) and test it for a
        contact against the wall's inward normal at the nearest wall point; returns the
        contact for the QP's force limit (a :class:`softnav.control.load_estimate.WallLimit`),
        None without one."""
        self._load_row, self._wall = {}, None
        if self.estimator is None:
            return None
        from softnav.control.load_estimate import WallLimit, contact_detected

        if fresh:
            dt = 0.0 if self._t_estimate is None else t - self._t_estimate
            self._t_estimate = t
            self._estimate = self.estimator.step(state.measured_kpa, pose.position_mm, pose.axis, dt)
        est = self._estimate
        inward = -np.asarray(self.cavity.normal_at(np.asarray(pose.position_mm, float)[None])[0], float)
        touching = contact_detected(est, inward)
        self._load_row = dict(
            force_estimate_n=est.force_n, force_covariance_n2=est.covariance_n2, contact_detected=touching
        )
        if not touching:
            return None
        self._wall = WallLimit.of(est, inward, self.cfg.controller.max_contact_force_n)
        return self._wall

    def _log_loads(self) -> None:
        """Log the step's force estimate and the contact it showed (:meth:`_estimate_loads`),
        and the simulated robot's true tip and wall forces; stop safe (``contact_force``) on
        a contact whose estimated push (along the wall's normal) is above
        ``controller.max_contact_force_n``."""
        row: dict = dict(self._load_row)
        load = getattr(getattr(self.robot, "tracker", None), "load", None)
        if load is not None:
            row["true_tip_force_n"] = load.tip_force_n()
            if hasattr(load, "contact_force_n"):  # plant.contact: the wall's force in the state read
                row["true_contact_force_n"] = load.contact_force_n()
        if row:
            self.log.loads(**row)
        wall = self._wall
        if wall is not None and wall.force_n > wall.limit_n:
            raise PoseFault(
                "contact_force",
                f"estimated wall force {wall.force_n:.3f} N above controller.max_contact_force_n = {wall.limit_n} N",
            )

    def start(self) -> None:
        """Greet both devices, clear a latched fault if asked, zero the pump's sensors (TARE), arm
        the pump and start the clock.

        The tracker first: a source of its own may take seconds to connect (a receiver
        process, a tracker's first frame), longer than the pump's session lives unfed."""
        self.tracker.hello()
        self.pump.hello()
        if self.reset_fault is not None:
            self.pump.reset_fault(self.reset_fault)
            self.log.event(0.0, "reset_fault", f"operator cleared {self.reset_fault}")
        # the sensors zeroed at atmosphere, as a lab does before a run
        zeroed = self.pump.tare(self.sleep)
        self.log.event(0.0, "tare", "pump sensors zeroed at atmosphere" if zeroed else "the pump has no TARE")
        self.pump.arm()
        self.t0 = self._last_sent = self._next = self.clock()
        self.log.event(0.0, "start", f"armed; {len(self.ref) - 1} steps at {self.cfg.track.rate_hz} Hz")

    def plan(self, n_steps: int) -> int:
        """Read where the robot points and prepend the approach; return the steps to run.

        A path whose first point lies farther than ``track.approach_tolerance_mm`` from the
        measured pointing is preceded by a lead-in: points from the pointing to the path's
        first point at the path's own median spacing (each chord point carried onto S along
        the ray from the tip), then ``track.approach_settle_steps`` steps on the first point.
        """
        pose, state = self.read()
        self._first = (pose, state)
        start = self._pointing(*((pose.position_mm, pose.axis) if self.feedback is None else self.feedback(self.u)))
        tr = self.cfg.track
        gap = float(np.linalg.norm(start - self.ref[0])) if np.all(np.isfinite(start)) else float("nan")
        if not (gap > tr.approach_tolerance_mm):  # NaN (no pointing): no lead-in either
            return n_steps
        spacing = float(np.median(np.linalg.norm(np.diff(self.ref, axis=0), axis=1)))
        m = max(1, math.ceil(gap / max(spacing, 1e-9)))
        lead = []
        for i in range(m):
            chord = start + (self.ref[0] - start) * (i / m)
            d = chord - pose.position_mm
            hits = self.cavity.intersect(pose.position_mm, d / np.linalg.norm(d))
            lead.append(hits.points[0] if hits.hit[0] else chord)
        lead += [self.ref[0]] * tr.approach_settle_steps
        self.n_approach = len(lead)
        self.targets = np.concatenate([np.asarray(lead), self.ref])
        self.log.event(
            self.clock() - self.t0,
            "approach",
            f"path starts {gap:.1f} mm from the pointing: {m} lead-in + {tr.approach_settle_steps} settle steps",
        )
        return n_steps + self.n_approach

    def _schedule(self, k: int) -> float:
        """Wait for step ``k``'s slot; a late step shifts the schedule (no catch-up bursts)."""
        if self._keeps_time:
            self.wait_until(self._next)
        now = self.clock()
        late = now - self._next
        if late > self.dt:
            self.overruns += 1
            self.log.event(now - self.t0, "overrun", f"step {k} started {1e3 * late:.1f} ms late")
        self._next = max(self._next + self.dt, now + 0.5 * self.dt)
        return now - self.t0

    def wait_until(self, deadline: float) -> None:
        """Sleep until ``deadline``, keeping the watchdog fed while the loop itself is alive."""
        while True:
            now = self.clock()
            if now >= deadline:
                return
            if now - self._last_sent >= self.heartbeat_s:
                self.pump.heartbeat()
                self._last_sent = self.clock()
            self.sleep(min(deadline - now, self.heartbeat_s))

    def read(self):
        """(pose, pump state): a tracker reading carried into the frame of the model by the
        host's registration (:class:`softnav.control.registration.Registration`, identity
        unless calibrated), and the pump state read with it; the pair passed the
        :class:`~softnav.control.monitor.TrackerMonitor` (freshness flag ``_fresh`` set)."""
        raw = self.tracker.pose()
        now = self.clock()
        state = self.pump.state()
        pose = self.registration.reading(raw)
        age = getattr(self.tracker, "age_s", None)
        self.pose_age_s = float(age(now)) if age is not None else float("nan")
        self._pressures = [*self._pressures[-1:], (now, np.asarray(state.measured_kpa, float))]
        self._fresh = self.monitor.check(pose, state.measured_kpa, now, age_s=self.pose_age_s)
        if self._fresh:
            self.ages.append(self.pose_age_s)
        return pose, state

    def pressure_at(self, t: float) -> np.ndarray:
        """The measured pressures (n,) kPa at host time ``t``: linear between the last two
        reads, held outside them."""
        (t0, u0), (t1, u1) = self._pressures[0], self._pressures[-1]
        if not t1 > t0 or not math.isfinite(t):
            return u1
        w = min(1.0, max(0.0, (t - t0) / (t1 - t0)))
        return u0 + w * (u1 - u0)

    def _filtered(self, state, position, axis):
        """The pose filter told the reading's age: predicted to the pressures when the
        reading was taken, corrected by it, then predicted on to the pressures now."""
        assert self.filter is not None
        if not self.pose_age_s > AGE_RESOLUTION_S:  # a fake clock's reading: no age to correct
            est = self.filter.step(state.measured_kpa, position, axis)
            return est.position_mm, est.axis
        self.filter.predict(self.pressure_at(self._pressures[-1][0] - self.pose_age_s))
        self.filter.update(position, axis)
        est = self.filter.advance(state.measured_kpa)
        return est.position_mm, est.axis

    def publish(self, t: float, pose, target, pointing, pressures) -> None:
        """Offer the step to the publisher, if any (never waits)."""
        if self.publisher is not None:
            self.publisher.offer(self.t0 + t, pose.position_mm, pose.axis, target, pointing, pressures)

    def clock_stats(self) -> dict:
        """``tracker_*`` and ``pose_age_*`` attributes of the run: the source's latency
        figures and the age of the readings used (median, 95th percentile, max; ms)."""
        stats = getattr(self.tracker, "stats", None)
        out = dict(stats()) if callable(stats) else {}
        ages = np.asarray([a for a in self.ages if math.isfinite(a)], float) * 1e3
        for label, q in (("median", 50.0), ("p95", 95.0), ("max", 100.0)):
            out[f"pose_age_{label}_ms"] = float(np.percentile(ages, q)) if ages.size else float("nan")
        return out

    def step(self, k: int) -> None:
        """Control step ``k``: read the pose, run the controller towards the next target, send and log."""
        t = self._schedule(k)
        if self._first is not None and k == 0:
            (pose, state), self._first = self._first, None
            self._fresh = True
        else:
            pose, state = self.read()
        true_pointing = self._true_pointing()
        pointing = self._pointing(pose.position_mm, pose.axis)
        target, target_next = self.targets[k], self.targets[k + 1]
        wall = self._estimate_loads(t, pose, state, self._fresh or k == 0)
        t_c = time.perf_counter()
        if self.feedback is not None:  # open loop: the model's pose at the command
            res = self.controller.step(self.u, *self.feedback(self.u), target_next, target, wall=wall)
            status = res.status
        elif self._fresh:
            position, axis = pose.position_mm, pose.axis
            if self.filter is not None:
                position, axis = self._filtered(state, position, axis)
            res = self.controller.step(self.u, position, axis, target_next, target, wall=wall)
            status = res.status
        else:  # a repeated reading: acting on it again would double the last step
            res = self.controller.hold(self.u, POSE_REPEATED, "tracker reading not new")
            status = POSE_REPEATED
        step_s = time.perf_counter() - t_c
        command = self.send(res.u_command)
        self.log.step(
            t,
            target,
            pointing,
            true_pointing,
            pose,
            state,
            command,
            status=APPROACH if k < self.n_approach else status,
            qp_status=res.qp_status,
            n_neighbours=res.n_neighbours,
            fov_deg=res.fov_deg_used,
            jacobian_cond=res.cond,
            step_seconds=step_s,
        )
        self._log_loads()
        self.publish(t, pose, target, pointing, state.measured_kpa)
        if k >= self.n_approach:
            self.monitor.error(t, float(np.linalg.norm(pointing - target)))

    def send(self, u) -> np.ndarray:
        """The host-side safety check (clip to [0, u_max], the previous command for a
        non-finite one; softnav.control.safety), then the setpoint to the pump; returns what
        was sent. With ``precompensate`` the model's pressure (kept as ``self.u``) is passed
        through it and checked again before it is sent."""
        command = safe_command(u, self.u_max, self.u)
        sent = command if self.precompensate is None else safe_command(self.precompensate(command), self.u_max, command)
        self.pump.set_pressure(sent)
        self._last_sent = self.clock()
        self.u = command
        return sent

    def _pointing(self, position, axis) -> np.ndarray:
        hits = self.cavity.intersect(position, axis)
        return hits.points[0] if hits.hit[0] else np.full(3, np.nan)

    def _true_pointing(self) -> np.ndarray:
        if self.robot is None:
            return np.full(3, np.nan)
        return self._pointing(*self.robot.tracker.true_pose())

    def vent(self) -> None:
        """Vent the pump at the end of a run (a failed vent is logged; the device watchdog vents)."""
        from softnav.plant.clients import DeviceError

        try:
            self.pump.vent()
            self.log.event(self.clock() - self.t0, "vent", "end of run")
        except DeviceError as exc:
            log.error("final vent not confirmed (%s); the device watchdog vents", exc)
            self.log.event(self.clock() - self.t0, "vent_failed", str(exc))


def run_steps(loop: ClosedLoop, n_steps: int, progress: bool) -> tuple[str, str]:
    """Run the steps (after the approach, if any); return (status, message).

    Device errors and refused tracker readings (:class:`PoseFault`) end the loop, never
    escape it."""
    from softnav.plant.clients import DeviceRefusedError, DeviceResetError, LinkError

    bar = _progress(progress, n_steps)
    try:
        loop.start()
        total = loop.plan(n_steps)
        for k in range(total):
            loop.step(k)
            bar.advance()
        return "completed", f"{n_steps} steps" + (f" after {loop.n_approach} approach steps" if loop.n_approach else "")
    except KeyboardInterrupt:
        return "interrupted", f"interrupted after {len(loop.log.rows['time_s'])} steps"
    except PoseFault as exc:
        loop.log.event(loop.clock() - loop.t0, exc.status, str(exc))
        return exc.status, str(exc)
    except DeviceRefusedError as exc:
        return "fault", _fault_message(loop, exc)
    except DeviceResetError as exc:
        return "device_reset", str(exc)
    except LinkError as exc:
        return "link_error", str(exc)
    finally:
        bar.close()


def _fault_message(loop: ClosedLoop, exc) -> str:
    from softnav.plant import protocol as P
    from softnav.plant.clients import DeviceError

    try:
        state = loop.pump.state()
        fault = P.FaultCode(state.fault).name if state.fault in set(P.FaultCode) else str(state.fault)
        return f"{exc}; pump fault {fault}, armed={state.armed}"
    except DeviceError:
        return str(exc)


class _progress:
    """A rich progress bar, or nothing."""

    def __init__(self, enabled: bool, total: int, label: str = "track") -> None:
        self._p = None
        if enabled:
            from rich.progress import Progress

            self._p = Progress(transient=True)
            self._p.start()
            self._task = self._p.add_task(label, total=total)

    def advance(self) -> None:
        if self._p is not None:
            self._p.advance(self._task)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None


def unreachable_points(ref: np.ndarray, table) -> int:
    """Trajectory points farther from every valid targeting point than 3 times the median
    spacing between neighbouring targets: outside the workspace the table covers."""
    from softnav.geometry.trajectory import reachable_mask

    tree = table.target_tree
    if tree.n < 2:
        return len(ref)
    d, _ = tree.query(tree.data, k=2)
    return int((~reachable_mask(ref, table, 3.0 * float(np.median(d[:, 1])))).sum())


def tracking_mask(status) -> np.ndarray:
    """Steps that count in the tracking statistics: all but the approach."""
    return np.asarray(status, dtype=object) != APPROACH


def summarise(data, status: str, message: str, output: Path, seconds: float) -> dict:
    """The run's summary: status, message, step counts, RMS and maximum of the measured and the
    true pointing error (mm) over the tracking steps, overruns, the output path and wall time (s)."""

    def stats(err):
        err = err[np.isfinite(err)]
        if not err.size:
            return float("nan"), float("nan")
        return float(np.sqrt(np.mean(err**2))), float(err.max())

    keep = tracking_mask(data.steps["status"])
    rms, worst = stats(np.asarray(data.steps["error_mm"])[keep])
    true_rms, true_max = stats(np.asarray(data.steps["true_error_mm"])[keep])
    overruns = int(np.sum(np.asarray(data.events["kind"]) == "overrun"))
    return {
        "status": status,
        "message": message,
        "steps": data.n_steps,
        "approach_steps": int((~keep).sum()),
        "rms_error_mm": rms,
        "max_error_mm": worst,
        "true_rms_error_mm": true_rms,
        "true_max_error_mm": true_max,
        "overruns": overruns,
        "output": str(output),
        "seconds": seconds,
    }
