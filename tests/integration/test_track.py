"""Closed-loop `softnav track` over a real pty against a plant that differs from the model.

The controller's lookup comes from the constant-curvature stand-in; the plant's truth
sweep from the same model made 10 % stiffer (bending per kPa / 1.1), served with the
configured hysteresis (0.5 kPa band), tracker noise (0.5 mm, 0.3 deg) and piston speed
limit. Every run is short (tens to 150 steps at 50 Hz).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.control import Controller
from softnav.control.loop import unreachable_points
from softnav.geometry.cavity import cavity_from_config
from softnav.hashing import file_hash
from softnav.io import schema
from softnav.lookup.targets import load_table
from softnav.plant.fem_plant import FemPlant
from softnav.plant.rig import make_devices
from softnav.plant.server import serve_pty
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP, TRACK
from softnav.stages import track as track_stage
from softnav.stages.base import RunContext
from softnav.stages.pump_sim import serve as pump_sim_serve

try:
    from .fault_proxy import FaultProxy, FaultRates
except ImportError:  # tests/ laid out without packages
    from fault_proxy import FaultProxy, FaultRates

STIFFER = 1.1
RATE_HZ = 50.0


@pytest.fixture(scope="module")
def files(tmp_path_factory, ci_config):
    d = tmp_path_factory.mktemp("track")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 15))
    schema.write_sweep(
        d / "truth.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 21, bend_rad_per_kpa=2.2 / 60.0 / STIFFER)
    )
    LOOKUP.run(ci_config, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    return d


def _cfg(ci_config, steps: int, **controller):
    c = ci_config
    return c.model_copy(
        update={
            "track": c.track.model_copy(update={"rate_hz": RATE_HZ, "max_steps": steps}),
            "trajectory": c.trajectory.model_copy(
                update={"kind": "figure_eight", "points_per_loop": 300, "loops": 1, "size_deg": 40.0, "size_mm": None}
            ),
            "controller": c.controller.model_copy(update={"gain": 1.0, **controller}),
        }
    )


@pytest.fixture
def captured(monkeypatch):
    """The in-process simulated robot of a track run (to check device-side truth), on a pty
    or on the fake clock (``track.realtime: false``)."""
    robots = []
    original = track_stage.simulated_robot

    def capture(*args, **kwargs):
        cm = original(*args, **kwargs)

        class _Wrap:
            def __enter__(self):
                robots.append(cm.__enter__())
                return robots[-1]

            def __exit__(self, *exc):
                return cm.__exit__(*exc)

        return _Wrap()

    def capture_fake(*args, **kwargs):
        robot, fake = original_fake(*args, **kwargs)
        robots.append(robot)
        return robot, fake

    original_fake = track_stage.fake_clock_robot
    monkeypatch.setattr(track_stage, "simulated_robot", capture)
    monkeypatch.setattr(track_stage, "fake_clock_robot", capture_fake)
    return robots


def test_closed_loop_tracks_with_model_mismatch(files, ci_config, captured):
    cfg = _cfg(ci_config, 150)
    out = files / "track.h5"
    info = TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    assert info.status == "completed" and info.steps == 150
    data = schema.read_track(out)
    s, u_max = data.steps, cfg.robot.u_max_kpa
    # every command and every true chamber pressure stays within [0, u_max] (a piston never
    # draws back past home, so a sensor zero's residual after the TARE cannot suck a chamber)
    assert np.all(s["command_kpa"] >= 0) and np.all(s["command_kpa"] <= u_max)
    pump = captured[0].pump
    true_p = pump.history().pressure_kpa
    assert true_p.min() >= -1e-9 and true_p.max() <= u_max + 1e-9
    assert not [e for e in pump.events() if e.kind in ("refused", "alarm")]
    # Error bounds. The path moves ~1.7 mm per step; with gain 1 the commanded step reaches
    # it within a step (piston settling < 20 ms), so the lag is well below 1 mm. The measured
    # pointing carries the tracker noise: 0.3 deg axis RMS at ~190 mm from the tip is ~1.0 mm,
    # 0.5 mm position RMS adds ~0.3 mm across the ray; the 0.5 kPa hysteresis band and the
    # 10 % stiffness error add ~0.5-1 mm where they are not yet corrected (measured on this
    # setup: RMS 1.2-1.7 mm measured, 0.9-1.3 mm true). Bounds: RMS 3 mm measured, 2.5 mm
    # true. Single steps spike where the path crosses the straight pose (u ~ 0, a corner of
    # the pressure box where the local linear model is poorest) and when a loaded machine
    # delays a step (overruns): max < 15 mm. The start-up from rest (first 10 steps) is left out.
    err, true_err = s["error_mm"][10:], s["true_error_mm"][10:]
    assert np.all(np.isfinite(err))
    rms, true_rms = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(true_err**2)))
    assert rms < 3.0 and true_rms < 2.5, (rms, true_rms)
    assert float(err.max()) < 15.0
    assert set(s["status"]) <= {"ok", "fallback_ls"}


def test_log_has_every_dataset(files, ci_config):
    cfg = _cfg(ci_config, 20)
    out = files / "short.h5"
    TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    data = schema.read_track(out)
    t, n = data.n_steps, cfg.robot.geometry.n_chambers
    assert t == 20
    for name, (_, trailing) in schema.TRACK_FIELDS.items():
        assert data.steps[name].shape == (t, *(n if d == "N" else d for d in trailing)), name
    gaps = np.diff(data.steps["time_s"])  # real time: never faster, late steps shift the rest
    # the median period within 5 ms (a quarter period): a step waits for a core on a shared
    # machine, by a few ms at load 6 on 2 cores; a loop at the wrong rate is off by more
    assert gaps.min() > 0.5 / RATE_HZ - 1e-3 and np.median(gaps) == pytest.approx(1 / RATE_HZ, abs=5e-3)
    # diagnostics present on every solved step (cond may be inf: a rank-2 fit when every
    # FOV neighbour shares a chamber at 0 kPa, as on the sweep's sector planes)
    assert data.steps["n_neighbours"].min() > n and not np.any(np.isnan(data.steps["jacobian_cond"]))
    ev = data.events
    kinds = set(zip(ev["device"], ev["kind"]))
    assert {
        ("pump", "boot"),
        ("pump", "tare"),  # the sensors zeroed at the session's start
        ("pump", "arm"),
        ("pump", "setpoint"),
        ("pump", "vent"),
        ("tracker", "hello"),
        ("host", "tare"),
        ("host", "start"),
        ("host", "stop"),
    } <= kinds
    assert np.all(np.diff(ev["time_s"]) >= 0)
    a = data.attrs
    assert a["status"] == "completed" and a["lookup_sha256"] == file_hash(files / "lookup.h5")
    assert a["truth_sha256"] == file_hash(files / "truth.h5") and a["kind"] == "track"
    assert a["config_sha256"] and a["n_chambers"] == n


def test_watchdog_trips_when_the_loop_freezes(files, ci_config, captured, monkeypatch):
    cfg = _cfg(ci_config, 40)
    watchdog = cfg.plant.watchdog_s
    original = Controller.step
    calls = [0]

    def freezing_step(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 8:
            time.sleep(2.5 * watchdog)  # the loop hangs inside the control law
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Controller, "step", freezing_step)
    out = files / "frozen.h5"
    with pytest.raises(track_stage.TrackAborted, match="WATCHDOG") as exc:
        TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    assert exc.value.summary.status == "fault"
    pump = captured[0].pump
    alarm = next(e for e in pump.events() if e.kind == "alarm")
    last_setpoint = [e for e in pump.events() if e.kind == "setpoint" and e.t < alarm.t][-1]
    latency = alarm.t - last_setpoint.t
    logging.getLogger(__name__).info("frozen loop: pump vented %.4f s after the last setpoint", latency)
    # vents after the watchdog time and within one device tick, plus real-time slack: the
    # device's threads wait for a core on a shared machine (test_link_faults.JITTER_S says
    # why 100 ms; the exact bound is checked there on the fake clock)
    assert watchdog < latency < watchdog + 0.002 + 0.1, latency
    hist = pump.history()
    assert np.all(hist.pressure_kpa[hist.t > alarm.t] == 0)
    assert not out.exists()  # an aborted run never takes the result's place ...
    data = schema.read_track(exc.value.summary.output)  # ... but its log is kept
    assert data.attrs["status"] == "fault" and data.n_steps == 7
    assert "WATCHDOG" in " ".join(data.events["detail"])


def test_pump_sim_serves_a_host_over_its_pty(files, ci_config):
    cfg = _cfg(ci_config, 25)
    ready, stop, result = threading.Event(), threading.Event(), {}

    def serve():
        summary = pump_sim_serve(
            cfg, truth_path=files / "truth.h5", stop=stop, on_ready=lambda p: (result.update(path=p), ready.set())
        )
        result.update(replies=summary.replies)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        assert ready.wait(10)
        info = TRACK.run(cfg, {"lookup": files / "lookup.h5"}, files / "port.h5", RunContext(port=result["path"]))
    finally:
        stop.set()
        thread.join(60)
    # the server thread holds a heap freeze (frozen_heap) until it returns: it must not outlive the test
    assert not thread.is_alive()
    assert info.status == "completed" and info.steps == 25
    data = schema.read_track(files / "port.h5")
    assert set(data.events["device"]) == {"host"}  # a separate device: only the host's events
    assert np.all(np.isnan(data.steps["true_error_mm"])) and data.attrs["link"] == result["path"]
    assert result["replies"] >= 3 * 25


def test_cli_track_runs_and_reports(files, ci_config, tmp_path):
    from softnav.cli import app

    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(_yaml(ci_config, steps=15))
    res = CliRunner().invoke(
        app,
        [
            "track",
            str(cfg_file),
            "--lookup",
            str(files / "lookup.h5"),
            "--truth",
            str(files / "truth.h5"),
            "-o",
            str(tmp_path / "t.h5"),
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "completed" in res.output and "RMS" in res.output
    res = CliRunner().invoke(
        app,
        [
            "track",
            str(cfg_file),
            "--lookup",
            str(tmp_path / "missing.h5"),
            "--truth",
            str(files / "truth.h5"),
            "-o",
            str(tmp_path / "t.h5"),
        ],
    )
    assert res.exit_code == 2 and "no such file" in res.output


def _yaml(cfg, steps: int) -> str:
    import yaml

    data = _cfg(cfg, steps).model_dump(mode="json")
    return yaml.safe_dump(data)


@pytest.mark.parametrize("case", ["noisy", "cut"])
def test_track_over_a_faulty_line_completes_or_stops_safe(files, ci_config, case):
    """host --pty--> FaultProxy --pty--> pump + tracker: never outside [0, u_max], safe stop."""
    rates = {
        "noisy": FaultRates(flip=1e-4, drop=1e-4, duplicate=1e-4, delay=1e-3, max_delay_s=0.01),
        "cut": FaultRates(flip=1e-4, drop=1e-4, cut_after_s=0.6),
    }[case]
    cfg = _cfg(ci_config, 60)
    pump, tracker = make_devices(cfg, FemPlant.from_file(files / "truth.h5"))
    out = files / f"faulty-{case}.h5"
    with serve_pty([pump, tracker]) as (path, server), FaultProxy(path, rates, seed=5) as proxy:
        try:
            info = TRACK.run(cfg, {"lookup": files / "lookup.h5"}, out, RunContext(port=proxy.host_path))
        except track_stage.TrackAborted as exc:
            info = exc.summary
            assert exc.args[0].startswith("track stopped")
            # "pump vented" only after an acknowledged vent: over a cut cable none can be
            truthful = "vent not confirmed: the device watchdog vents within" if case == "cut" else "vented"
            assert truthful in exc.args[0], exc.args[0]
        time.sleep(cfg.plant.watchdog_s + 0.05)  # a lost vent is covered by the watchdog
        assert not pump.armed and np.all(pump.true_pressure() == 0)
    hist, u_max = pump.history(), cfg.robot.u_max_kpa
    for name in ("command_kpa", "setpoint_kpa", "pressure_kpa"):
        values = getattr(hist, name)
        assert values.min(initial=0) >= -1e-9 and values.max(initial=0) <= u_max + 1e-9, name
    assert server.error is None
    data = schema.read_track(info.output)
    assert data.attrs["status"] == info.status and data.n_steps == info.steps
    if case == "noisy":  # sparse faults: the retries absorb them
        assert info.status == "completed" and info.steps == 60
    else:
        assert info.status in ("link_error", "fault") and info.steps < 60


def _ctrl_c_at_step(monkeypatch, step: int) -> None:
    """Make the controller's ``step``-th call raise KeyboardInterrupt (an operator's Ctrl-C)."""
    original, calls = Controller.step, [0]

    def interrupted_step(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == step:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Controller, "step", interrupted_step)


def test_ctrl_c_stops_cleanly_vents_and_keeps_the_log(files, ci_config, captured, monkeypatch):
    _ctrl_c_at_step(monkeypatch, 6)
    out = files / "interrupted.h5"
    info = TRACK.run(
        _cfg(ci_config, 40), {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext()
    )
    assert info.status == "interrupted" and info.steps == 5
    pump = captured[0].pump
    assert not pump.armed and np.all(pump.true_pressure() == 0)
    assert [e for e in pump.events() if e.kind == "vent"][-1].detail == "host"
    assert not out.exists() and schema.read_track(info.output).attrs["status"] == "interrupted"


def test_ctrl_c_under_the_cache_never_stamps_the_old_track(files, ci_config, captured, monkeypatch):
    """The review's case on the real track stage: a completed run is stamped; after a gain
    change, Ctrl-C in the run vents, keeps its log (track.aborted.h5) and raises Interrupted
    (exit 130); the old track.h5 is kept but no longer stamped, so neither key takes it."""
    from softnav.errors import Interrupted
    from softnav.stages.cache import read_stamp, run_cached, stage_key, up_to_date

    out, inputs = files / "cached" / "track.h5", {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}
    first = _cfg(ci_config, 8)
    run_cached(TRACK, first, inputs, out, RunContext(), echo=lambda s: None)
    old, key1 = out.read_bytes(), stage_key(TRACK, first, inputs).key
    assert up_to_date(out, key1)
    _ctrl_c_at_step(monkeypatch, 6)
    second = _cfg(ci_config, 40, gain=0.63)
    with pytest.raises(Interrupted, match="track did not complete") as err:
        run_cached(TRACK, second, inputs, out, RunContext(), echo=lambda s: None)
    assert err.value.exit_code == 130
    assert out.read_bytes() == old and read_stamp(out) is None
    assert not up_to_date(out, key1) and not up_to_date(out, stage_key(TRACK, second, inputs).key)
    aborted = schema.read_track(out.with_name("track.aborted.h5"))
    assert aborted.attrs["status"] == "interrupted" and not captured[-1].pump.armed


def test_cli_pump_sim_prints_its_pty_and_stops_on_sigterm(files, ci_config, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from softnav.plant.clients import PumpClient, TrackerClient
    from softnav.plant.link import open_link

    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(_yaml(ci_config, steps=5))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from softnav.cli import app; app(prog_name='softnav')",
            "pump-sim",
            str(cfg_file),
            "--truth",
            str(files / "truth.h5"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), (path, proc.stderr.read() if proc.poll() is not None else "")
        with open_link(path) as link:
            pump, tracker = PumpClient(link, timeout_s=0.2), TrackerClient(link, timeout_s=0.2)
            assert pump.hello().n_chambers == 3 and tracker.hello().kind == 2
            assert np.linalg.norm(tracker.pose().axis) == pytest.approx(1.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert "stopped after" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_unreachable_trajectory_points_are_reported(files, ci_config):
    """A figure-eight inside the sampled workspace has no unreachable point; one centred
    80 deg off the axis (the PCC table bends 97 deg at most, so its far lobe lies
    beyond) has some, and exactly those farther from every target than the threshold."""
    cavity = cavity_from_config(ci_config.cavity)
    table = load_table(files / "lookup.h5", cavity)
    inside = track_stage.reference_path(_cfg(ci_config, 10), cavity, None, None)
    assert unreachable_points(inside, table) == 0
    far_cfg = _cfg(ci_config, 10).model_copy(
        update={
            "trajectory": ci_config.trajectory.model_copy(
                update={"center_direction": (1.0, 0.0, 0.18), "size_deg": 60.0, "size_mm": None}
            )
        }
    )
    far = track_stage.reference_path(far_cfg, cavity, None, None)
    n = unreachable_points(far, table)
    tree = table.target_tree
    d_nn = np.median(tree.query(tree.data, k=2)[0][:, 1])
    dist = tree.query(far)[0]
    assert n == int((dist > 3.0 * d_nn).sum()) and 0 < n < len(far)


# ------------------------------------------------------------ host-side pose checks, approach


def _faulty_tracker(monkeypatch, after: int, fault):
    """Wrap the host's TrackerClient.pose: readings from call ``after`` on go through ``fault``."""
    from softnav.plant import clients

    original = clients.TrackerClient.pose
    calls, fresh = [0], []

    def pose(self):
        calls[0] += 1
        reading = original(self)
        if calls[0] < after:
            fresh.append(reading)
            return reading
        return fault(reading, fresh[-1])

    monkeypatch.setattr(clients.TrackerClient, "pose", pose)
    return fresh


def _aborted(files, cfg, name):
    with pytest.raises(track_stage.TrackAborted) as exc:
        TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, files / name, RunContext())
    return exc.value


@pytest.mark.parametrize(
    "status, fault",
    [
        ("bad_pose", lambda r, last: type(r)(np.full(3, np.nan), r.axis, r.t_s)),
        # 30 mm in one 20 ms period: the limit is 400 mm/s * 0.02 s + 5 mm = 13 mm
        ("pose_jump", lambda r, last: type(r)(r.position_mm + np.array([30.0, 0.0, 0.0]), r.axis, r.t_s)),
    ],
)
def test_refused_tracker_reading_stops_safe(files, ci_config, captured, monkeypatch, status, fault):
    """A NaN reading (which used to raise an uncaught ValueError) or a jump: the loop stops
    with its own status, vents, writes the log and the stage raises TrackAborted with the
    pose exit code. The ninth reading is bad: plan() takes reading 1 (used by step 0), so
    steps 0-7 are logged."""
    _faulty_tracker(monkeypatch, 9, fault)
    exc = _aborted(files, _cfg(ci_config, 40), f"{status}.h5")
    assert exc.summary.status == status and exc.exit_code == track_stage.EXIT_POSE == 3
    assert f"track stopped ({status})" in str(exc) and "\n" not in str(exc)
    pump = captured[0].pump
    assert not pump.armed and np.all(pump.true_pressure() == 0)
    assert [e for e in pump.events() if e.kind == "vent"][-1].detail == "host"
    data = schema.read_track(exc.summary.output)
    assert data.attrs["status"] == status and data.n_steps == 8
    assert status in set(data.events["kind"])


def test_frozen_tracker_is_vented_within_two_periods(files, ci_config, captured, monkeypatch):
    """The tracker keeps answering with its last reading (same timestamp) from reading 11
    on: two repeated readings hold the command (status pose_repeated), the third, 3 periods
    after the last new one, stops the loop; the pump is vented within 2 periods of that.
    On the fake clock: the rule is the host's, in periods, and no scheduler blurs them."""
    fresh = _faulty_tracker(monkeypatch, 11, lambda r, last: last)
    cfg = _cfg(ci_config, 40)
    cfg = cfg.model_copy(update={"track": cfg.track.model_copy(update={"realtime": False})})
    exc = _aborted(files, cfg, "stale.h5")
    assert exc.summary.status == "stale_pose" and exc.exit_code == 3
    period = 1.0 / cfg.track.rate_hz
    pump = captured[0].pump
    vent = [e for e in pump.events() if e.kind == "vent" and e.detail == "host"][-1]
    # the tracker's timestamps and the pump's events share the fake clock
    since = vent.t - (fresh[-1].t_s + 3 * period)
    logging.getLogger(__name__).info("frozen tracker: vented %.4f s after 3 periods without a new reading", since)
    assert -1e-9 < since < 2 * period, since  # not before the 3 periods are up
    data = schema.read_track(exc.summary.output)
    assert list(data.steps["status"][-2:]) == ["pose_repeated"] * 2
    np.testing.assert_array_equal(data.steps["command_kpa"][-1], data.steps["command_kpa"][-3])


def test_path_away_from_the_pointing_is_approached_first(files, ci_config):
    """A figure-eight centred 15 deg off the rest pointing starts ~40 mm away: a lead-in at
    the path's own speed, marked approach and left out of the statistics, brings the
    robot there; the tracking after it is as good as from a path that starts in place
    (bounds of test_closed_loop_tracks_with_model_mismatch)."""
    cfg = _cfg(ci_config, 120)
    off = np.radians(15.0)
    cfg = cfg.model_copy(
        update={"trajectory": cfg.trajectory.model_copy(update={"center_direction": (np.sin(off), 0.0, np.cos(off))})}
    )
    out = files / "approach.h5"
    info = TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    s = schema.read_track(out).steps
    approach = s["status"] == "approach"
    n = int(approach.sum())
    assert info.status == "completed" and info.approach_steps == n and info.steps == 120 + n
    assert np.all(approach[:n]) and not approach[n:].any()
    assert float(s["error_mm"][0]) < 3.0  # the lead-in starts where the robot points (noise)
    gap = float(np.linalg.norm(s["pointing_mm"][0] - s["target_mm"][n]))
    ref = track_stage.reference_path(cfg, cavity_from_config(cfg.cavity), None, None)
    spacing = float(np.median(np.linalg.norm(np.diff(ref, axis=0), axis=1)))
    assert gap > 30.0 and n == math.ceil(gap / spacing) + cfg.track.approach_settle_steps
    err = s["error_mm"][n:]
    assert float(np.sqrt(np.mean(err**2))) < 3.0 and info.rms_error_mm == pytest.approx(float(np.sqrt(np.mean(err**2))))
    assert float(err.max()) < 15.0
