"""The host's tracker checks (softnav.control.monitor) against a man in the middle that
rewrites the tracker's POSE replies and re-signs them (pose_tamper.py).

Setup as test_track.py: the controller's lookup from the constant-curvature stand-in, the
plant 10 % stiffer (an uncalibrated model: ``track.model_error_mm`` at its default bound),
hysteresis, 0.5 mm / 0.3 deg tracker noise, the ci robot at 50 Hz. ``track`` runs on the
fake clock (the same firmware and clients through a DirectLink), ``teleop`` in real time on
a pty. Each fault starts 1.5 s (tracker clock) into the run; the run must stop with exit
code 3, the pump vented by the host within 1 s of the fault's first reading (pump event
clock = tracker clock: both the in-process clock of the run), the log written with the event.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.io import schema
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP, TELEOP, TRACK
from softnav.stages import track as track_stage
from softnav.stages.base import RunContext

try:
    from . import pose_tamper as T
except ImportError:  # tests/ laid out without packages
    import pose_tamper as T  # type: ignore[no-redef]

STIFFER = 1.1
ONSET_S = 1.5
log = logging.getLogger(__name__)

FAULTS = {
    "frozen": (T.frozen, ("tracker_frozen", "innovation_drift")),  # the latter while the model moves
    "clock_jump": (T.clock_jump, ("clock_jump",)),
    "drift": (T.drift, ("innovation_drift",)),
}


@pytest.fixture(scope="module")
def files(tmp_path_factory, ci_config):
    d = tmp_path_factory.mktemp("monitor")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 15))
    schema.write_sweep(
        d / "truth.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 21, bend_rad_per_kpa=2.2 / 60.0 / STIFFER)
    )
    LOOKUP.run(ci_config, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    (d / "stick.csv").write_text("time_s,dx,dy\n0,1,0\n0.8,0,1\n1.6,-1,0\n2.4,0,-1\n3.2,0,0\n")
    return d


def _cfg(ci_config, steps: int = 150, realtime: bool = False):
    c = ci_config
    return c.model_copy(
        update={
            "track": c.track.model_copy(update={"rate_hz": 50.0, "max_steps": steps, "realtime": realtime}),
            "trajectory": c.trajectory.model_copy(
                update={"kind": "figure_eight", "points_per_loop": 300, "loops": 1, "size_deg": 40.0, "size_mm": None}
            ),
        }
    )


@pytest.fixture
def tamper(monkeypatch):
    """Put a PoseTamper with ``fault`` between the host and the devices of the next run
    (fake clock: around the DirectLink; real time: around the host's opened link)."""
    made = []

    def install(fault):
        from softnav.plant import link as link_mod

        original_robot, original_open = track_stage.fake_clock_robot, link_mod.open_link

        def robot(cfg, plant):
            sim, fake = original_robot(cfg, plant)
            made.append((T.PoseTamper(sim.server, fault), sim))
            sim.server = made[-1][0]
            return sim, fake

        def open_link(url, *args, **kwargs):
            made.append((T.PoseTamper(original_open(url, *args, **kwargs), fault), None))
            return made[-1][0]

        monkeypatch.setattr(track_stage, "fake_clock_robot", robot)
        monkeypatch.setattr(link_mod, "open_link", open_link)
        return made

    return install


def _host_vent(pump) -> float:
    return [e for e in pump.events() if e.kind == "vent" and e.detail == "host"][-1].t


@pytest.mark.parametrize("name", list(FAULTS))
def test_track_stops_on_a_rewritten_tracker_within_1_s(files, ci_config, tamper, name):
    """Frozen values with a running clock, a 10 s clock jump with a 60 mm offset, a 10 mm/s
    drift, each from 1.5 s into the run and re-signed: exit 3 (their own status), the pump
    vented by the host within 1 s of the first forged reading, disarmed at 0 kPa, the log kept
    with the event. (The review measured on main: exit 0 for all three.)"""
    make, statuses = FAULTS[name]
    made = tamper(make(ONSET_S))
    with pytest.raises(track_stage.TrackAborted) as info:
        inputs = {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}
        TRACK.run(_cfg(ci_config), inputs, files / f"{name}.h5", RunContext())
    exc = info.value
    proxy, sim = made[-1]
    assert proxy.rewritten > 0 and proxy.onset_s is not None
    status = exc.summary.status
    assert status in statuses and exc.exit_code == 3, exc.summary.message
    latency = _host_vent(sim.pump) - proxy.onset_s
    log.info("%s: %s after %.3f s: %s", name, status, latency, exc.summary.message)
    assert 0.0 <= latency <= 1.0, latency
    assert not sim.pump.armed and np.all(sim.pump.true_pressure() == 0)
    data = schema.read_track(exc.summary.output)
    assert data.attrs["status"] == status and status in set(data.events["kind"])
    assert float(data.steps["time_s"][-1]) >= ONSET_S - 0.1  # the log runs up to the fault


def test_clean_fake_clock_run_has_no_false_alarm_and_keeps_a_margin(files, ci_config):
    """The same run untouched completes; every test statistic stays below half its threshold
    (margins in track.h5's monitor_* attributes; measured values in docs/track.md)."""
    out = files / "clean.h5"
    info = TRACK.run(_cfg(ci_config), {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    assert info.status == "completed"
    attrs = schema.read_track(out).attrs
    margins = {k: float(v) for k, v in attrs.items() if k.startswith("monitor_")}
    log.info("clean run: %s", margins)
    assert set(margins) == {
        "monitor_clock_jump",
        "monitor_innovation",
        "monitor_innovation_drift",
        "monitor_tracker_frozen",
        "monitor_tracking_error",
    }
    assert all(0.0 <= v < 0.5 for v in margins.values()), margins


def _stale(onset_s):
    """From ``onset_s`` on, the last reading before it, timestamp and all (a stalled tracker)."""
    held: list = []

    def fault(pose, t):
        if t < onset_s:
            held[:] = [pose]
            return None
        return held[0]

    return fault


def _jump(onset_s):
    """From ``onset_s`` on, the position 20 mm off."""
    return T.clock_jump(onset_s, 0.0, (20.0, 0.0, 0.0))


TELEOP_FAULTS = {**FAULTS, "stale": (_stale, ("stale_pose",)), "jump_20mm": (_jump, ("pose_jump", "innovation"))}


@pytest.mark.parametrize("name", list(TELEOP_FAULTS))
def test_teleop_stops_on_a_rewritten_tracker_within_1_s(files, ci_config, tamper, captured_teleop, name):
    """Tele-operation against the same faults, a stale pose and a 20 mm jump (real time, a
    pty): exit 3 within 1 s, teleop.h5 written with the event. (On main teleop had no pose
    checks: a stale pose drove chamber 3 to 55 kPa with exit 0, a 20 mm jump was accepted.)"""
    make, statuses = TELEOP_FAULTS[name]
    made = tamper(make(ONSET_S))
    cfg = _cfg(ci_config, realtime=True)
    out = files / f"teleop_{name}.h5"
    from softnav.stages.teleop import TeleopAborted, TeleopOptions

    with pytest.raises(TeleopAborted) as info:
        TELEOP.run(
            cfg,
            {"lookup": files / "lookup.h5", "truth": files / "truth.h5"},
            out,
            RunContext(options=TeleopOptions(source=str(files / "stick.csv"), window=False)),
        )
    exc = info.value
    proxy, robot = made[-1][0], captured_teleop[-1]
    status = exc.summary.status
    assert status in statuses and exc.exit_code == 3, exc.summary.message
    latency = _host_vent(robot.pump) - proxy.onset_s
    log.info("teleop %s: %s after %.3f s: %s", name, status, latency, exc.summary.message)
    assert 0.0 <= latency <= 1.0, latency
    assert not robot.pump.armed
    data = schema.read_teleop(out)
    assert data.track.attrs["status"] == status and status in set(data.track.events["kind"])


@pytest.fixture
def captured_teleop(monkeypatch):
    """The in-process simulated robot of a teleop run."""
    robots = []
    original = track_stage.simulated_robot

    class _Wrap:
        def __init__(self, cm):
            self.cm = cm

        def __enter__(self):
            robots.append(self.cm.__enter__())
            return robots[-1]

        def __exit__(self, *exc):
            return self.cm.__exit__(*exc)

    monkeypatch.setattr(track_stage, "simulated_robot", lambda *a, **k: _Wrap(original(*a, **k)))
    return robots


def test_cli_teleop_nan_pose_stops_cleanly_and_lost_input_exits_nonzero(files, ci_config, tmp_path, monkeypatch):
    """A NaN pose (on main: an uncaught ValueError, no teleop.h5) is a clean stop: exit 3,
    teleop.h5 written with status bad_pose; a lost input (on main: exit 0) exits 1."""
    import yaml

    from softnav.cli import app
    from softnav.control import teleop as teleop_mod
    from softnav.plant import protocol as P

    cfg = _cfg(ci_config, realtime=True)
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    base = ["teleop", str(cfg_file), "--lookup", str(files / "lookup.h5"), "--truth", str(files / "truth.h5")]
    base += ["--input", str(files / "stick.csv"), "--no-window"]
    from softnav.plant import link as link_mod

    original_open = link_mod.open_link

    def nan(pose, t):
        return P.Pose(np.full(3, np.nan), pose.axis, pose.t_s) if t >= 0.5 else None

    monkeypatch.setattr(link_mod, "open_link", lambda url, *a, **k: T.PoseTamper(original_open(url, *a, **k), nan))
    res = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "nan.h5")])
    assert res.exit_code == 3, res.output
    assert schema.read_teleop(tmp_path / "nan.h5").track.attrs["status"] == "bad_pose"
    monkeypatch.setattr(link_mod, "open_link", original_open)

    class Gone(teleop_mod.ScriptedInput):
        def poll(self, t):
            if t > 0.3:
                raise teleop_mod.InputLost("gamepad disconnected")
            return super().poll(t)

    from softnav.stages import teleop as teleop_stage

    rows = teleop_mod.read_script(files / "stick.csv")
    monkeypatch.setattr(teleop_stage, "open_source", lambda *a: (Gone(rows), None))
    res = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "lost.h5")])
    assert res.exit_code == 1, res.output
    assert schema.read_teleop(tmp_path / "lost.h5").track.attrs["status"] == "input_lost"
