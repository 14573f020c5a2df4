"""`softnav teleop` against the simulated robot: a scripted stick moves the pointing point
in the virtual camera's image plane.

Setup as tests/integration/test_track.py: the controller's lookup from the
constant-curvature stand-in (15 x 15 per sector), the plant 10 % stiffer (21 x 21), default
plant (hysteresis, tracker noise, piston rate), the ci robot, 50 Hz. Runs of 2 s (100 steps).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.io import schema
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP, TELEOP
from softnav.stages.base import RunContext
from softnav.stages.teleop import TeleopOptions

STIFFER = 1.1
RATE_HZ = 50.0
SPEED = 20.0


@pytest.fixture(scope="module")
def files(tmp_path_factory, ci_config):
    d = tmp_path_factory.mktemp("teleop")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 15))
    schema.write_sweep(
        d / "truth.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 21, bend_rad_per_kpa=2.2 / 60.0 / STIFFER)
    )
    LOOKUP.run(ci_config, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    (d / "right_up.csv").write_text("time_s,dx,dy\n0,1,0\n1,0,1\n2,0,0\n")
    return d


def _cfg(ci_config, **teleop):
    c = ci_config
    return c.model_copy(
        update={
            "track": c.track.model_copy(update={"rate_hz": RATE_HZ}),
            "teleop": c.teleop.model_copy(update={"speed_mm_s": SPEED, **teleop}),
        }
    )


def _direction_deg(data: schema.TeleopData, t0: float, t1: float, which: str = "true_pointing_mm") -> tuple:
    """Angle (deg) of the pointing's motion over [t0, t1] in the image plane of the camera
    at t0 (atan2 of its camera_y and camera_x components), and the distance moved (mm)."""
    s, tel = data.track.steps, data.teleop
    t = s["time_s"]
    i0, i1 = int(np.searchsorted(t, t0)), int(np.searchsorted(t, t1)) - 1
    d = s[which][i1] - s[which][i0]
    cx, cy = tel["camera_x"][i0], tel["camera_y"][i0]
    return math.degrees(math.atan2(d @ cy, d @ cx)), float(np.linalg.norm(d)), float(d @ cx), float(d @ cy)


def test_scripted_right_then_up_moves_the_pointing_along_camera_x_then_y(files, ci_config):
    cfg = _cfg(ci_config)
    out = files / "teleop.h5"
    info = TELEOP.run(
        cfg,
        {"lookup": files / "lookup.h5", "truth": files / "truth.h5"},
        out,
        RunContext(options=TeleopOptions(source=str(files / "right_up.csv"), window=False)),
    )
    assert info.status == "completed" and 90 <= info.steps <= 100 and info.held_steps == 0
    assert data_time_ok(out)
    data = schema.read_teleop(out)
    s, tel, u_max = data.track.steps, data.teleop, cfg.robot.u_max_kpa
    assert np.all(s["command_kpa"] >= 0) and np.all(s["command_kpa"] <= u_max)
    assert np.all(s["pressure_kpa"] >= -0.5) and np.all(s["pressure_kpa"] <= u_max + 0.5)  # sensor noise 0.05 kPa
    # the input column is the script, row by row: right for t < 1 s, up after
    t = s["time_s"]
    np.testing.assert_array_equal(tel["input"][t < 0.98], np.tile([1.0, 0.0], (int(np.sum(t < 0.98)), 1)))
    np.testing.assert_array_equal(tel["input"][t > 1.02], np.tile([0.0, 1.0], (int(np.sum(t > 1.02)), 1)))
    # camera axes are orthonormal and orthogonal to the measured tip axis
    for cam in ("camera_x", "camera_y"):
        np.testing.assert_allclose(np.linalg.norm(tel[cam], axis=1), 1.0, atol=1e-9)
        np.testing.assert_allclose(
            np.einsum("ij,ij->i", tel[cam], s["tip_axis"] / np.linalg.norm(s["tip_axis"], axis=1)[:, None]),
            0.0,
            atol=1e-9,
        )
    # Direction of motion over each 1 s segment, shifted by 0.1 s for the loop's lag (a
    # step of the controller plus the piston settling): the commanded direction is 0 deg
    # (+camera_x), then 90 deg (+camera_y); target: within 20 deg. The speed is 20 mm/s, so
    # about 18 mm per 0.9 s window; the hysteresis band and stiffer plant slow the start.
    ang_r, dist_r, dx_r, dy_r = _direction_deg(data, 0.1, 1.0)
    ang_u, dist_u, dx_u, dy_u = _direction_deg(data, 1.1, 2.0)
    print(f"right: {ang_r:.1f} deg, {dist_r:.1f} mm; up: {ang_u:.1f} deg, {dist_u:.1f} mm")
    assert dx_r > abs(dy_r) and dy_u > abs(dx_u)  # dominant component, right sign
    assert abs(ang_r) < 20.0 and abs(ang_u - 90.0) < 20.0, (ang_r, ang_u)
    assert 0.5 * SPEED * 0.9 < dist_r < 1.5 * SPEED * 0.9 and 0.5 * SPEED * 0.9 < dist_u < 1.5 * SPEED * 0.9
    # the measured pointing (tracker noise 0.5 mm, 0.3 deg) agrees
    ang_m, _, _, _ = _direction_deg(data, 0.1, 1.0, "pointing_mm")
    assert abs(ang_m) < 20.0


def test_no_input_holds_the_pressures_after_the_deadman_time(files, ci_config, tmp_path):
    script = tmp_path / "stop.csv"
    script.write_text("time_s,dx,dy\n0,1,0\n0.5,,\n2.0,,\n")  # input stops at 0.5 s
    cfg = _cfg(ci_config, deadman_s=1.0)
    out = tmp_path / "dead.h5"
    ctx = RunContext(options=TeleopOptions(source=str(script), window=False))
    info = TELEOP.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, ctx)
    data = schema.read_teleop(out)
    s = data.track.steps
    t, status = s["time_s"], np.asarray(s["status"])
    held = status == "deadman"
    # held exactly on the steps more than 1 s after the last step with input (the last one
    # before 0.5 s), to the end, with one command
    t_last = t[np.all(np.isfinite(data.teleop["input"]), axis=1)].max()
    # the steps run in real time: one late by a shared machine's stall (tens of ms) shifts
    # the rest, so the last step before 0.5 s may be a few periods before it
    assert 0.4 < t_last < 0.5
    np.testing.assert_array_equal(held, t - t_last > 1.0)
    assert held.sum() >= 10
    cmds = s["command_kpa"][held]
    assert np.ptp(cmds, axis=0).max() == 0.0 and info.held_steps == int(held.sum())
    assert "deadman" in set(data.track.events["kind"])
    assert np.all(np.isnan(data.teleop["input"][t > 0.5 + 1e-9]))


def data_time_ok(path) -> bool:
    """Every logged step lies before the script's end (2 s)."""
    return bool(schema.read_teleop(path).track.steps["time_s"].max() < 2.0)


def _cli(args):
    from softnav.cli import app

    return CliRunner().invoke(app, args)


def test_cli_teleop_runs_and_refuses_bad_input(files, ci_config, tmp_path):
    import yaml

    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(_cfg(ci_config).model_dump(mode="json")))
    base = ["teleop", str(cfg_file), "--lookup", str(files / "lookup.h5"), "--truth", str(files / "truth.h5")]
    short = tmp_path / "short.csv"
    short.write_text("0,0.5,0\n0.2,0,0\n")
    res = _cli([*base, "--input", str(short), "--no-window", "-o", str(tmp_path / "t.h5")])
    assert res.exit_code == 0, res.output
    assert "teleop (script): completed (" in res.output
    steps = schema.read_teleop(tmp_path / "t.h5").track.steps  # 10 steps on time; fewer if late
    assert 1 <= len(steps["time_s"]) <= 10 and steps["time_s"].max() < 0.2
    bad = tmp_path / "bad.csv"
    for text, message in (
        ("0,2,0\n1,0,0\n", "line 1: dx = 2.0: outside [-1, 1]"),
        ("0,0,0\n", "needs at least two rows"),
        ("0,0,0\n0,1,0\n", "row 2: times must increase"),
        ("0,a,0\n1,0,0\n", "line 1: not numbers"),
    ):
        bad.write_text(text)
        res = _cli([*base, "--input", str(bad), "--no-window", "-o", str(tmp_path / "b.h5")])
        assert res.exit_code == 2 and message in res.output and res.output.count("\n") == 1, (text, res.output)
    res = _cli([*base, "--input", "joystick", "--no-window", "-o", str(tmp_path / "b.h5")])
    assert res.exit_code == 2 and "expected gamepad, keyboard or a CSV file" in res.output
    res = _cli([*base, "--input", "keyboard", "--no-window", "-o", str(tmp_path / "b.h5")])
    assert res.exit_code == 2 and "needs a display" in res.output
    # no gamepad here: pygame missing or no device, one line either way
    res = _cli([*base, "--input", "gamepad", "--no-window", "-o", str(tmp_path / "b.h5")])
    assert res.exit_code == 2 and res.output.count("\n") == 1
    assert "needs the teleop extra" in res.output or "no gamepad" in res.output
    assert not (tmp_path / "b.h5").exists()


@pytest.fixture
def sdl_dummy(monkeypatch):
    """pygame with SDL's dummy video driver: a real (offscreen) window and event queue."""
    pg = pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("DISPLAY", ":dummy")  # display_available(): a display "exists"
    yield pg
    pg.quit()


def test_live_window_draws_reads_arrows_and_closing_it_is_a_lost_input(sdl_dummy, ci_config, monkeypatch):
    from softnav.control.teleop import Deflection, InputLost, LiveWindow
    from softnav.geometry.cavity import cavity_from_config

    pg = sdl_dummy
    win = LiveWindow(ci_config, cavity_from_config(ci_config.cavity), size_px=200)
    assert win.poll(0.0) == Deflection(0.0, 0.0, present=False)  # no key held: no input
    pose = SimpleNamespace(position_mm=np.array([0.0, 0.0, 60.0]), axis=np.array([0.0, 0.0, 1.0]))
    win.update(1.0, pose, np.array([0.0, 0.0, 250.0]), Deflection(1.0, 0.0))
    shot = pg.surfarray.array3d(win.screen)
    assert shot.std() > 5  # the cavity is drawn (checker and shading)
    assert tuple(shot[100 + 30, 100]) == (0, 90, 255)  # the commanded direction: +x from the centre, in blue
    # the status strip, top left: one box a piece, in its level's colour, top to bottom
    from softnav.view.status import LEVEL_COLOURS, RunState

    state = RunState("vented", "OVERPRESSURE", (1,), 53.5, "stale")
    win._drawn = -1e9
    win.update(1.5, pose, np.array([0.0, 0.0, 250.0]), Deflection(1.0, 0.0), state)
    column = [tuple(c) for c in pg.surfarray.array3d(win.screen)[5, :100]]
    boxes = [c for i, c in enumerate(column) if i == 0 or c != column[i - 1]]
    want = [tuple(pg.Color(LEVEL_COLOURS[lv]))[:3] for lv in ("off", "alarm", "warn", "warn")]
    assert [c for c in boxes if c in want] == want  # VENTED, the fault, the ceiling, a stale tracker
    pressed = {pg.K_RIGHT: True, pg.K_UP: True}
    monkeypatch.setattr(
        pg.key, "get_pressed", lambda: type("K", (), {"__getitem__": lambda s, k: pressed.get(k, False)})()
    )
    assert win.poll(2.0) == Deflection(1.0, 1.0, present=True)
    pg.event.post(pg.event.Event(pg.QUIT))
    with pytest.raises(InputLost, match="window closed"):
        win.poll(3.0)
    win.close()


def test_closing_the_window_ends_the_run_and_vents(sdl_dummy, files, ci_config, monkeypatch, tmp_path):
    from softnav.control import teleop as teleop_mod
    from softnav.stages import track as track_stage

    robots = []
    original = track_stage.simulated_robot

    class _Capture:
        def __init__(self, *a, **k):
            self.cm = original(*a, **k)

        def __enter__(self):
            robots.append(self.cm.__enter__())
            return robots[-1]

        def __exit__(self, *exc):
            return self.cm.__exit__(*exc)

    monkeypatch.setattr(track_stage, "simulated_robot", _Capture)
    update = teleop_mod.LiveWindow.update

    states, final = [], []

    def closing_update(self, t, *args):
        states.append(args[3])
        if t > 0.5:
            sdl_dummy.event.post(sdl_dummy.event.Event(sdl_dummy.QUIT))
        return update(self, t, *args)

    show = teleop_mod.LiveWindow.show_state
    monkeypatch.setattr(teleop_mod.LiveWindow, "update", closing_update)
    monkeypatch.setattr(teleop_mod.LiveWindow, "show_state", lambda self, st: (final.append(st), show(self, st)))
    out = tmp_path / "closed.h5"
    from softnav.stages.teleop import TeleopAborted

    with pytest.raises(TeleopAborted) as exc:  # a lost input exits non-zero (1), its log written
        TELEOP.run(
            _cfg(ci_config),
            {"lookup": files / "lookup.h5", "truth": files / "truth.h5"},
            out,
            RunContext(options=TeleopOptions(source=str(files / "right_up.csv"), window=True)),
        )
    info = exc.value.summary
    assert exc.value.exit_code == 1
    assert info.status == "input_lost" and "window closed" in info.message
    data = schema.read_teleop(out)
    assert data.n_steps < 40 and data.track.steps["time_s"].max() < 0.6  # stopped at the close
    pump = robots[0].pump
    assert not pump.armed and np.all(pump.true_pressure() == 0)  # vented
    assert "input_lost" in set(data.track.events["kind"]) and "vent" in set(data.track.events["kind"])
    # the window's strip: armed with no fault while running, vented at the end (the pump's ACK)
    assert states and all(st.pump == "armed" and st.fault == "" and st.tracker in ("ok", "stale") for st in states)
    assert [(st.pump, st.fault, st.tracker) for st in final] == [("vented", "", "ok")]


def test_gamepad_poll_maps_the_stick_and_the_deadman_button():
    """GamepadInput.poll on a stand-in joystick: stick up (axis 1 = -1) is +y, the dead zone
    zeroes small deflections, the released button disables, an unplugged pad is lost."""
    from softnav.control.teleop import Deflection, GamepadInput, InputLost

    class Stick:
        axes, buttons = [0.5, -1.0], [1]

        def get_axis(self, i):
            return self.axes[i]

        def get_button(self, i):
            return self.buttons[i]

        def get_numbuttons(self):
            return len(self.buttons)

    events: list = []
    pg = SimpleNamespace(JOYDEVICEREMOVED=1543, event=SimpleNamespace(get=lambda: [events.pop()] if events else []))
    pad = object.__new__(GamepadInput)
    pad.pg, pad.js, pad.button, pad.deadzone = pg, Stick(), 0, 0.08
    assert pad.poll(0.0) == Deflection(0.5, 1.0, present=True, enabled=True)
    pad.js.axes = [0.05, -0.02]  # inside the dead zone
    assert pad.poll(0.1) == Deflection(0.0, 0.0, present=True, enabled=True)
    pad.js.buttons = [0]
    assert pad.poll(0.2).enabled is False
    pad.button = 3  # a button the pad does not have counts as released
    assert pad.poll(0.3).enabled is False
    events.append(SimpleNamespace(type=1543))
    with pytest.raises(InputLost, match="disconnected"):
        pad.poll(0.4)


def test_a_released_deadman_button_holds_at_once(files, ci_config, monkeypatch, tmp_path):
    from softnav.control.teleop import Deflection
    from softnav.stages import teleop as teleop_stage

    class Pad:  # right at full deflection; the dead-man button released from 0.5 s
        name, duration_s = "pad", 1.2

        def poll(self, t):
            return Deflection(1.0, 0.0, present=True, enabled=t < 0.5)

        def close(self):
            pass

    monkeypatch.setattr(teleop_stage, "open_source", lambda *a: (Pad(), None))
    out = tmp_path / "released.h5"
    TELEOP.run(_cfg(ci_config), {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    s = schema.read_teleop(out).track.steps
    held = np.asarray(s["status"]) == "deadman"
    np.testing.assert_array_equal(held, s["time_s"] >= 0.5)
    assert np.ptp(s["command_kpa"][held], axis=0).max() == 0.0  # the pressures held: one command
    assert np.ptp(s["command_kpa"][~held], axis=0).max() > 1.0  # while it moved before


def test_teleop_loop_state_reads_the_pump_the_last_command_and_the_reading():
    """TeleopLoop.run_state: the pump's STATE (disarmed, SENSOR_PV = 4 latched) wins over the
    host's "start"; the last command at the ceiling; a repeated reading is stale."""
    from softnav.control.teleop import TeleopLoop
    from softnav.view.status import RunState

    tl = SimpleNamespace(
        loop=SimpleNamespace(_fresh=False, u=np.array([53.5, 20.0, 0.0]), u_max=53.5),
        log=SimpleNamespace(host_events=[(0.0, "host", "start", "armed")]),
    )
    assert TeleopLoop.run_state(tl, 1.0) == RunState("armed", "", (0,), 53.5, "stale")
    pump = SimpleNamespace(armed=False, fault=4)
    assert TeleopLoop.run_state(tl, 1.0, pump) == RunState("vented", "SENSOR_PV", (0,), 53.5, "stale")
    tl.log.host_events.append((1.2, "host", "pose_jump", "tip moved 20 mm"))
    tl.loop._fresh = True
    assert TeleopLoop.run_state(tl, 2.0).pieces()[3] == ("tracker refused: pose_jump", "alarm")
