"""Stage ``track``: the closed loop of the paper's experiment over the pump protocol -> track.h5.

The figure-eight (``cfg.trajectory``) on the cavity surface S is followed by the
FEM-lookup controller (:class:`softnav.control.Controller` on lookup.h5), with
the tip pose fed back from the tracker and the pressures sent as absolute pump
setpoints, at ``cfg.track.rate_hz`` in real time. Without a port the simulated
robot (:mod:`softnav.plant.fem_plant` on a truth sweep of the *modified* robot
``plant_config(cfg)``) is served on a pseudo-terminal in a background thread.

One step ``k`` of the loop (row ``k`` of the log):

1. wait for ``t_k = k / rate_hz`` (sending heartbeats while waiting);
2. read the tracker pose and the pump state; the pointing point is the tracker
   ray intersected with S; ``error_k = |pointing_k - ref_k|``;
3. the controller steps from the last command towards ``ref_{k+1}``;
4. the command is clipped to ``[0, u_max]`` (and asserted) and sent; the
   setpoint also feeds the pump's watchdog, so a frozen loop trips it.

The loop ends after the trajectory (or ``cfg.track.max_steps``), on Ctrl-C
(status "interrupted"), on a device refusal or fault ("fault"), a device reboot
("device_reset") or a dead link ("link_error"). In every case the pump is vented
and the log so far is written; the last three raise :class:`TrackAborted` after
writing it. See docs/track.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softnav.config import Config, section_hash
from softnav.control import Controller, ControllerParams
from softnav.errors import InputError, SoftnavError
from softnav.io import schema

log = logging.getLogger(__name__)

__all__ = ["run", "TrackAborted", "controller_params", "reference_path", "truth_plant", "safe_command"]


class TrackAborted(SoftnavError):
    """The loop stopped in the safe state (vented) before the end; the log is written.

    Attributes
    ----------
    summary : dict
        What :func:`run` would have returned.
    """

    def __init__(self, message: str, summary: dict) -> None:
        super().__init__(message)
        self.summary = summary


# ------------------------------------------------------------------------ set-up

def controller_params(cfg: Config) -> ControllerParams:
    """ControllerParams from ``cfg.controller`` and ``cfg.robot.u_max_kpa``."""
    c = cfg.controller.model_dump()
    return ControllerParams(u_max_kpa=cfg.robot.u_max_kpa, **c)


def reference_path(cfg: Config, cavity, trajectory: str | Path | None = None,
                   base_dir: str | Path | None = None) -> np.ndarray:
    """The target points on S, (R, 3) mm: ``cfg.trajectory`` or a CSV file (overrides it)."""
    from softnav.geometry import trajectory as tr

    t = cfg.trajectory
    try:
        if trajectory is not None or t.kind == "csv":
            path = Path(trajectory if trajectory is not None else _resolve(t.csv_file, base_dir))
            one = tr.polyline_on_surface(tr.load_csv(path), cavity, t.spacing_mm)
            return np.vstack([one] * t.loops)
        if t.kind == "helix":
            return tr.helix(cavity, np.asarray(t.center_direction), t.helix_start_deg, t.helix_end_deg,
                            t.helix_turns, t.points_per_loop * t.loops)
        return tr.figure_eight(cavity, np.asarray(t.center_direction), t.size_deg, t.size_mm,
                               t.points_per_loop, t.loops, t.shape)
    except ValueError as exc:
        raise InputError(f"trajectory: {exc}") from None


def _resolve(name: str | None, base_dir) -> Path:
    if not name:
        raise InputError("trajectory.kind = 'csv' needs trajectory.csv_file or --trajectory")
    path = Path(name)
    return path if path.is_absolute() or base_dir is None else Path(base_dir) / path


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def truth_key(cfg: Config) -> str:
    """Content hash of what the truth sweep depends on (robot, solver, sweep of plant_config)."""
    from softnav.plant.fem_plant import plant_config

    p = plant_config(cfg)
    return hashlib.sha256("".join(section_hash(s) for s in (p.robot, p.solver, p.sweep)).encode()).hexdigest()


def truth_plant(cfg: Config, truth_path: str | Path | None, cache_dir: str | Path,
                progress: bool = False):
    """(FemPlant, sha256 of its sweep file): from ``truth_path``, or from a truth sweep of
    ``plant_config(cfg)`` computed by the sweep stage and cached as
    ``cache_dir/truth_sweep-<key>.h5`` (reused while the key matches)."""
    from softnav.plant.fem_plant import FemPlant, plant_config

    if truth_path is None:
        try:
            from softnav.stages import sweep_stage
        except ImportError:
            raise InputError("no --truth sweep given and the sweep stage is not available in this "
                             "build; pass --truth truth_sweep.h5") from None
        truth_path = Path(cache_dir) / f"truth_sweep-{truth_key(cfg)[:12]}.h5"
        if not truth_path.exists():
            log.info("computing the truth sweep of the plant -> %s", truth_path)
            truth_path.parent.mkdir(parents=True, exist_ok=True)
            sweep_stage.run(plant_config(cfg), truth_path, progress=progress)
    try:
        plant = FemPlant.from_file(truth_path)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{truth_path}: cannot build the plant ({exc})") from None
    if plant.n_chambers != cfg.robot.geometry.n_chambers:
        raise InputError(f"{truth_path}: {plant.n_chambers} chambers, config has {cfg.robot.geometry.n_chambers}")
    return plant, file_sha256(truth_path)


def safe_command(u: np.ndarray, u_max_kpa: float, fallback: np.ndarray) -> np.ndarray:
    """The host-side limit: ``u`` clipped to ``[0, u_max]`` (``fallback`` if not finite)."""
    u = np.asarray(u, dtype=float)
    if not np.all(np.isfinite(u)):
        log.warning("non-finite command %s replaced by the previous one", u.tolist())
        u = np.asarray(fallback, dtype=float)
    u = np.clip(u, 0.0, u_max_kpa)
    assert np.all(u >= 0.0) and np.all(u <= u_max_kpa), u
    return u


@dataclass
class SimulatedRobot:
    """The in-process device side: plant, devices and the server on a pty."""

    path: str
    pump: object
    tracker: object
    server: object


@contextlib.contextmanager
def simulated_robot(cfg: Config, plant, tick_s: float = 0.002):
    """Serve the plant's pump and tracker on a fresh pty; yield a :class:`SimulatedRobot`."""
    from softnav.plant.fem_plant import make_devices
    from softnav.plant.server import serve_pty

    pump, tracker = make_devices(cfg, plant)
    with serve_pty([pump, tracker], tick_s=tick_s) as (path, server):
        yield SimulatedRobot(path, pump, tracker, server)


# --------------------------------------------------------------------------- log

@dataclass
class _Log:
    """Rows of the track log, appended step by step."""

    n: int
    rows: dict = field(default_factory=lambda: {name: [] for name in schema.TRACK_FIELDS})
    host_events: list = field(default_factory=list)

    def add(self, **row) -> None:
        for name in schema.TRACK_FIELDS:
            self.rows[name].append(row[name])

    def event(self, t: float, kind: str, detail: str = "") -> None:
        self.host_events.append((t, "host", kind, detail))

    def steps(self) -> dict:
        out = {}
        for name, (dtype, trailing) in schema.TRACK_FIELDS.items():
            shape = (len(self.rows[name]),) + tuple(self.n if d == "N" else d for d in trailing)
            out[name] = np.array(self.rows[name], dtype=object if dtype == "str" else dtype).reshape(shape)
        return out


def _events(log_: _Log, robot: SimulatedRobot | None, t0: float) -> dict:
    rows = list(log_.host_events)
    if robot is not None:
        for name, device in (("pump", robot.pump), ("tracker", robot.tracker)):
            rows += [(e.t - t0, name, e.kind, e.detail) for e in device.events()]
    rows.sort(key=lambda r: r[0])
    cols = list(zip(*rows)) if rows else [(), (), (), ()]
    return {"time_s": np.array(cols[0], dtype=float), "device": np.array(cols[1], dtype=object),
            "kind": np.array(cols[2], dtype=object), "detail": np.array(cols[3], dtype=object)}


# -------------------------------------------------------------------------- loop

class _Loop:
    """The control loop over one pump and one tracker client."""

    def __init__(self, cfg: Config, controller: Controller, cavity, ref: np.ndarray, pump, tracker,
                 robot: SimulatedRobot | None, log_: _Log) -> None:
        self.cfg, self.controller, self.cavity, self.ref = cfg, controller, cavity, ref
        self.pump, self.tracker, self.robot, self.log = pump, tracker, robot, log_
        self.u_max = cfg.robot.u_max_kpa
        self.dt = 1.0 / cfg.track.rate_hz
        self.heartbeat_s = cfg.plant.watchdog_s / 4.0
        self.u = np.zeros(cfg.robot.geometry.n_chambers)
        self.t0 = self._next = time.monotonic()
        self._last_sent = self.t0
        self.overruns = 0

    def start(self) -> None:
        self.pump.hello()
        self.tracker.hello()
        self.pump.arm()
        self.t0 = self._last_sent = self._next = time.monotonic()
        self.log.event(0.0, "start", f"armed; {len(self.ref) - 1} steps at {self.cfg.track.rate_hz} Hz")

    def _schedule(self, k: int) -> float:
        """Wait for step ``k``'s slot; a late step shifts the schedule (no catch-up bursts)."""
        if self.cfg.track.realtime:
            self.wait_until(self._next)
        now = time.monotonic()
        late = now - self._next
        if late > self.dt:
            self.overruns += 1
            self.log.event(now - self.t0, "overrun", f"step {k} started {1e3 * late:.1f} ms late")
        self._next = max(self._next + self.dt, now + 0.5 * self.dt)
        return now - self.t0

    def wait_until(self, deadline: float) -> None:
        """Sleep until ``deadline``, keeping the watchdog fed while the loop itself is alive."""
        while True:
            now = time.monotonic()
            if now >= deadline:
                return
            if now - self._last_sent >= self.heartbeat_s:
                self.pump.heartbeat()
                self._last_sent = time.monotonic()
            time.sleep(min(deadline - now, self.heartbeat_s))

    def step(self, k: int) -> None:
        t = self._schedule(k)
        pose = self.tracker.pose()
        true_pointing = self._true_pointing()
        state = self.pump.state()
        pointing = self._pointing(pose.position_mm, pose.axis)
        t_c = time.perf_counter()
        res = self.controller.step(self.u, pose.position_mm, pose.axis, self.ref[k + 1])
        step_s = time.perf_counter() - t_c
        command = safe_command(res.u_command, self.u_max, self.u)
        self.pump.set_pressure(command)
        self._last_sent = time.monotonic()
        self.u = command
        target = self.ref[k]
        self.log.add(time_s=t, target_mm=target, pointing_mm=pointing,
                     error_mm=float(np.linalg.norm(pointing - target)),
                     true_pointing_mm=true_pointing, true_error_mm=float(np.linalg.norm(true_pointing - target)),
                     tip_position_mm=pose.position_mm, tip_axis=pose.axis,
                     pressure_kpa=state.measured_kpa, command_kpa=command, status=res.status,
                     qp_status=res.qp_status, n_neighbours=res.n_neighbours, fov_deg=res.fov_deg_used,
                     jacobian_cond=res.cond, step_seconds=step_s)

    def _pointing(self, position, axis) -> np.ndarray:
        hits = self.cavity.intersect(position, axis)
        return hits.points[0] if hits.hit[0] else np.full(3, np.nan)

    def _true_pointing(self) -> np.ndarray:
        if self.robot is None:
            return np.full(3, np.nan)
        return self._pointing(*self.robot.tracker.true_pose())

    def vent(self) -> None:
        from softnav.plant.clients import DeviceError

        try:
            self.pump.vent()
            self.log.event(time.monotonic() - self.t0, "vent", "end of run")
        except DeviceError as exc:
            log.error("final vent not confirmed (%s); the device watchdog vents", exc)
            self.log.event(time.monotonic() - self.t0, "vent_failed", str(exc))


def _run_steps(loop: _Loop, n_steps: int, progress: bool) -> tuple[str, str]:
    """Run the steps; return (status, message). Device errors end the loop, never escape."""
    from softnav.plant.clients import DeviceRefusedError, DeviceResetError, LinkError

    bar = _progress(progress, n_steps)
    try:
        loop.start()
        for k in range(n_steps):
            loop.step(k)
            bar.advance()
        return "completed", f"{n_steps} steps"
    except KeyboardInterrupt:
        return "interrupted", f"interrupted after {len(loop.log.rows['time_s'])} steps"
    except DeviceRefusedError as exc:
        return "fault", _fault_message(loop, exc)
    except DeviceResetError as exc:
        return "device_reset", str(exc)
    except LinkError as exc:
        return "link_error", str(exc)
    finally:
        bar.close()


def _fault_message(loop: _Loop, exc) -> str:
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

    def __init__(self, enabled: bool, total: int) -> None:
        self._p = None
        if enabled:
            from rich.progress import Progress

            self._p = Progress(transient=True)
            self._p.start()
            self._task = self._p.add_task("track", total=total)

    def advance(self) -> None:
        if self._p is not None:
            self._p.advance(self._task)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None


# --------------------------------------------------------------------------- run

def run(cfg: Config, lookup_path: str | Path, output: str | Path, truth_path: str | Path | None = None,
        port: str | None = None, trajectory: str | Path | None = None, progress: bool = False,
        base_dir: str | Path | None = None) -> dict:
    """Run the closed loop and write track.h5 atomically.

    Parameters
    ----------
    cfg : Config
    lookup_path : path
        lookup.h5 of the controller's model.
    output : path
        track.h5 to (re)write.
    truth_path : path, optional
        Truth sweep of the simulated robot (ignored with ``port``); default: computed
        for ``plant_config(cfg)`` and cached beside ``output``.
    port : str, optional
        Serial port / pyserial URL of a real (or separately simulated) robot.
    trajectory : path, optional
        CSV polyline (x,y,z mm) replacing ``cfg.trajectory``'s path.
    progress : bool
        Show a progress bar.
    base_dir : path, optional
        Folder of the config file (relative cavity mesh and trajectory files).

    Returns
    -------
    dict
        ``status``, ``message``, ``steps``, ``rms_error_mm``, ``max_error_mm`` (measured
        pointing), ``true_rms_error_mm``, ``true_max_error_mm`` (noise-free, simulated
        device only; NaN otherwise), ``overruns`` (steps started more than one period
        late), ``output`` and the run time ``seconds``.

    Raises
    ------
    TrackAborted
        A fault, device reset or link error stopped the loop (log written, pump vented).
    InputError
        Unreadable inputs.
    """
    from softnav.stages import lookup_stage

    output = Path(output)
    table, cavity = lookup_stage.load(cfg, lookup_path, base_dir)
    ref = reference_path(cfg, cavity, trajectory, base_dir)
    n_steps = len(ref) - 1 if cfg.track.max_steps is None else min(len(ref) - 1, cfg.track.max_steps)
    if n_steps < 1:
        raise InputError("trajectory: needs at least two points")
    controller = Controller(table, cavity, controller_params(cfg))
    # build the lazy indexes now, not inside the first real-time step
    table.target_tree, table.pressure_tree, table.target_bounds, table.coarse_targets  # noqa: B018
    import osqp  # noqa: F401  (first import ~30 ms)
    unreachable = _unreachable(ref, table)
    if unreachable:
        log.warning("trajectory: %d of %d points lie outside the sampled workspace (farther from every "
                    "sample's targeting point than 3 sample spacings)", unreachable, len(ref))
    if (1 + cfg.track.retries) * cfg.track.timeout_s >= cfg.plant.watchdog_s:
        log.warning("track.timeout_s * (1 + track.retries) = %.3f s >= plant.watchdog_s = %.3f s: "
                    "a retried setpoint may arrive after the watchdog has vented",
                    (1 + cfg.track.retries) * cfg.track.timeout_s, cfg.plant.watchdog_s)
    truth_sha = ""
    with contextlib.ExitStack() as stack:
        robot = None
        if port is None:
            plant, truth_sha = truth_plant(cfg, truth_path, output.parent, progress)
            robot = stack.enter_context(simulated_robot(cfg, plant))
        link_name = port if port is not None else f"simulated pty {robot.path}"
        summary = _run_on_link(cfg, controller, cavity, ref, n_steps, port or robot.path, robot,
                               progress, output,
                               {"lookup_sha256": file_sha256(lookup_path), "truth_sha256": truth_sha,
                                "link": link_name, "unreachable_points": unreachable})
    summary["unreachable_points"] = unreachable
    if summary["status"] not in ("completed", "interrupted"):
        raise TrackAborted(f"track stopped ({summary['status']}): {summary['message']}; pump vented; "
                           f"log of {summary['steps']} steps in {summary['output']}", summary)
    return summary


def _unreachable(ref: np.ndarray, table) -> int:
    """Trajectory points farther from every valid targeting point than 3 times the median
    spacing between neighbouring targets: outside the workspace the table covers."""
    from softnav.geometry.trajectory import reachable_mask

    tree = table.target_tree
    if tree.n < 2:
        return len(ref)
    d, _ = tree.query(tree.data, k=2)
    return int((~reachable_mask(ref, table, 3.0 * float(np.median(d[:, 1])))).sum())


def _run_on_link(cfg, controller, cavity, ref, n_steps, url, robot, progress, output, attrs) -> dict:
    from softnav.plant.clients import PumpClient, TrackerClient
    from softnav.plant.link import open_link

    t_start = time.monotonic()
    log_ = _Log(cfg.robot.geometry.n_chambers)
    tr = cfg.track
    with open_link(url) as link:
        pump = PumpClient(link, tr.retries, tr.timeout_s, u_max_kpa=cfg.robot.u_max_kpa)
        tracker = TrackerClient(link, tr.retries, tr.timeout_s)
        loop = _Loop(cfg, controller, cavity, ref, pump, tracker, robot, log_)
        try:
            status, message = _run_steps(loop, n_steps, progress)
        finally:
            loop.vent()
    log_.event(time.monotonic() - loop.t0, "stop", f"{status}: {message}")
    if status != "completed":
        log.warning("track %s: %s", status, message)
    data = schema.TrackData(steps=log_.steps(), events=_events(log_, robot, loop.t0), attrs={
        "config_sha256": section_hash(cfg), **attrs, "status": status, "message": message,
        "rate_hz": tr.rate_hz, "u_max_kpa": cfg.robot.u_max_kpa,
        "n_chambers": cfg.robot.geometry.n_chambers, "trajectory_points": len(ref)})
    output.parent.mkdir(parents=True, exist_ok=True)
    if status != "completed":
        # an aborted run keeps its log (the events say why) but never replaces a result
        output = output.with_name(output.stem + ".aborted" + output.suffix)
    schema.write_track(output, data)
    return _summary(data, status, message, output, time.monotonic() - t_start)


def _summary(data, status: str, message: str, output: Path, seconds: float) -> dict:
    def stats(err):
        err = err[np.isfinite(err)]
        if not err.size:
            return float("nan"), float("nan")
        return float(np.sqrt(np.mean(err**2))), float(err.max())

    rms, worst = stats(np.asarray(data.steps["error_mm"]))
    true_rms, true_max = stats(np.asarray(data.steps["true_error_mm"]))
    overruns = int(np.sum(np.asarray(data.events["kind"]) == "overrun"))
    return {"status": status, "message": message, "steps": data.n_steps, "rms_error_mm": rms,
            "max_error_mm": worst, "true_rms_error_mm": true_rms, "true_max_error_mm": true_max,
            "overruns": overruns, "output": str(output), "seconds": seconds}
