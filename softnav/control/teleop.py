"""Tele-operation (paper Sec. IV, Fig. 5): a 2-D stick deflection drives the pointing point
in the virtual camera's image plane, resolved by the same Jacobian and QP as ``track``.

One step ``k`` (row ``k`` of the log), at ``cfg.track.rate_hz``:

1. wait for the slot (:class:`softnav.control.loop.ClosedLoop`'s schedule and heartbeats);
2. read the tracker pose and the pump state; the camera frame ``(x_L, y_L, z_L)`` of the
   measured axis (:func:`softnav.geometry.frames.tip_frame`), the pointing point ``P`` (tip
   ray on S) at distance ``D`` from the tip;
3. read the input ``(dx, dy)`` in ``[-1, 1]^2``: a desired velocity ``v = speed_mm_s (dx,
   dy)`` of ``P`` along ``(x_L, y_L)``. Over one period that is the image step ``d =
   v / (rate D)`` (normalised image units: a lateral ``s`` mm at depth ``D`` is ``s / D``);
   the **commanded point** is the hit on S of the camera ray through ``d``;
4. the controller (:class:`softnav.control.controller.Controller`, unchanged) is handed the
   hit on S of the ray through ``d / gain`` as its next target, so that its operator term
   ``gain * y(target)`` is exactly ``d``: the same FOV neighbours, Jacobian and QP as a
   tracked path;
5. the command passes :func:`softnav.control.safety.safe_command` and is sent.

Dead-man: no input for ``teleop.deadman_s`` (or a released dead-man button) holds the
current pressures (status ``deadman``, no controller step); a lost input or window raises
:class:`InputLost`, which ends the run (status ``input_lost``, exit code 1), and the pump is
vented (the caller's ``finally``). Every reading passes the track loop's tracker checks
(:class:`softnav.control.monitor.TrackerMonitor`: a NaN, stale, jumping, frozen or drifting
reading, a clock jump, a reading away from the model, a pointing error that stays large
while the operator drives): the run stops with that status, vented, its log written, exit
code 3.
The log is the track log (``target_mm`` = the point commanded at the previous step, the one
the robot should point at now) plus the input and the camera axes per step.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from softnav._optional import require
from softnav.control.loop import POSE_REPEATED, ClosedLoop, TrackLog
from softnav.errors import InputError
from softnav.geometry.frames import tip_frame

__all__ = ["DEADMAN", "Deflection", "InputLost", "ScriptedInput", "TeleopLoop", "read_script", "run_teleop"]

#: status of a step held by the dead-man rule
DEADMAN = "deadman"


class InputLost(Exception):
    """The input device or the live window went away: the run ends and the pump vents."""


@dataclass(frozen=True)
class Deflection:
    """One input reading: ``(dx, dy)`` in ``[-1, 1]`` (+x right, +y up in the camera
    image), ``present`` False when the source has no input now, ``enabled`` False when the
    dead-man button is released."""

    dx: float = 0.0
    dy: float = 0.0
    present: bool = True
    enabled: bool = True


def read_script(path: str | Path) -> np.ndarray:
    """(R, 3) rows ``time_s, dx, dy`` of a CSV of scripted deflections (header optional).

    ``dx``, ``dy`` in ``[-1, 1]``, or both empty / ``nan`` for "no input" from that time on
    (the dead-man rule then holds the pressures after ``deadman_s``). Times start at >= 0 and
    increase strictly; the run ends at the last row's time.

    Raises
    ------
    InputError
        Missing file, a malformed row (the message names the line), a value outside [-1, 1].
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    rows = []
    with path.open(newline="") as f:
        for line_no, rec in enumerate(csv.reader(f), 1):
            if not rec or not "".join(rec).strip() or rec[0].strip().startswith("#"):
                continue
            if line_no == 1 and rec[0].strip().lower().startswith("time"):
                continue
            if len(rec) != 3:
                raise InputError(f"{path}: line {line_no}: expected time_s,dx,dy, got {len(rec)} fields")
            try:
                t, dx, dy = (float(v) if v.strip() else math.nan for v in rec)
            except ValueError:
                raise InputError(f"{path}: line {line_no}: not numbers: {','.join(rec)!r}") from None
            if not math.isfinite(t) or t < 0:
                raise InputError(f"{path}: line {line_no}: time_s = {t}: must be finite and >= 0")
            for name, v in (("dx", dx), ("dy", dy)):
                if math.isfinite(v) and abs(v) > 1.0:
                    raise InputError(f"{path}: line {line_no}: {name} = {v}: outside [-1, 1]")
                if math.isinf(v):
                    raise InputError(f"{path}: line {line_no}: {name} = {v}: not finite")
            rows.append((t, dx, dy))
    if len(rows) < 2:
        raise InputError(f"{path}: needs at least two rows time_s,dx,dy (the run ends at the last)")
    arr = np.array(rows, float)
    if np.any(np.diff(arr[:, 0]) <= 0):
        bad = int(np.argmax(np.diff(arr[:, 0]) <= 0)) + 2
        raise InputError(f"{path}: row {bad}: times must increase")
    return arr


class ScriptedInput:
    """Deflections from :func:`read_script`: each row holds until the next row's time."""

    name = "script"

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = np.asarray(rows, float)
        self.duration_s = float(self.rows[-1, 0])

    def poll(self, t: float) -> Deflection:
        """The deflection of the script row in force at ``t`` (s); absent before the first row."""
        i = int(np.searchsorted(self.rows[:, 0], t + 1e-12, side="right")) - 1
        if i < 0:
            return Deflection(present=False)
        _, dx, dy = self.rows[i]
        if not (math.isfinite(dx) and math.isfinite(dy)):
            return Deflection(present=False)
        return Deflection(float(dx), float(dy))

    def close(self) -> None:
        """Nothing to release."""
        pass


@dataclass
class TeleopRecord:
    """The per-step teleop columns (``/teleop/*`` of teleop.h5)."""

    input: list = field(default_factory=list)
    camera_x: list = field(default_factory=list)
    camera_y: list = field(default_factory=list)

    def arrays(self) -> dict:
        n = len(self.input)
        return {
            "input": np.asarray(self.input, float).reshape(n, 2),
            "camera_x": np.asarray(self.camera_x, float).reshape(n, 3),
            "camera_y": np.asarray(self.camera_y, float).reshape(n, 3),
        }


class TeleopLoop:
    """The tele-operation loop, composed on :class:`ClosedLoop` (its schedule, heartbeats,
    pointing and vent) with the operator's input in place of a reference path."""

    def __init__(self, cfg, controller, cavity, pump, tracker, robot, log_: TrackLog, source, window=None) -> None:
        self.loop = ClosedLoop(cfg, controller, cavity, np.zeros((2, 3)), pump, tracker, robot, log_)
        self.cfg, self.controller, self.cavity, self.source, self.window = cfg, controller, cavity, source, window
        self.pump, self.tracker, self.log = pump, tracker, log_
        self.record = TeleopRecord()
        self.speed = cfg.teleop.speed_mm_s
        self.deadman_s = cfg.teleop.deadman_s
        self.gain = controller.params.gain
        self._last_input = 0.0
        self._commanded: np.ndarray | None = None
        self._holding = False
        self._pump_state = None  # the pump's last STATE

    @property
    def u(self) -> np.ndarray:
        """The last commanded pressures (N,) kPa."""
        return self.loop.u

    def start(self) -> None:
        """Start the closed loop and log the input source and speed."""
        self.loop.start()
        self.log.event(0.0, "teleop", f"input {self.source.name}, {self.speed:g} mm/s at full deflection")

    def _ray_hit(self, position, rot, image_xy) -> np.ndarray:
        d = rot @ np.array([image_xy[0], image_xy[1], 1.0])
        hits = self.cavity.intersect(position, d / np.linalg.norm(d))
        return hits.points[0] if hits.hit[0] else np.full(3, np.nan)

    def step(self, k: int) -> bool:
        """One step; False (nothing done) once the input has ended (a script's last row)."""
        loop = self.loop
        t = loop._schedule(k)
        if t >= getattr(self.source, "duration_s", math.inf):
            return False
        pose, state = loop.read()  # the host's registration and tracker checks, as in track
        self._pump_state = state
        true_pointing = loop._true_pointing()
        pointing = loop._pointing(pose.position_mm, pose.axis)
        inp = self.source.poll(t)
        if self.window is not None:
            self.window.update(t, pose, pointing, inp, self.run_state(t, state))  # may raise InputLost
        if inp.present and inp.enabled:
            self._last_input = t
        try:
            rot = tip_frame(np.asarray(pose.axis, float) / np.linalg.norm(pose.axis))
        except ValueError:
            rot = np.full((3, 3), np.nan)
        target = self._commanded if self._commanded is not None else pointing
        dead = (t - self._last_input) > self.deadman_s or not inp.enabled
        t_c = time.perf_counter()
        repeated = not loop._fresh  # acting on a repeated reading again would double the last step
        if dead or repeated or not np.all(np.isfinite(rot)) or not np.all(np.isfinite(pointing)):
            if dead and not self._holding:
                self.log.event(t, "deadman", "no input" if inp.enabled else "dead-man button released")
            self._holding = dead
            command, status, qp, nn, fov, cond = (
                loop.u.copy(),
                DEADMAN if dead else POSE_REPEATED if repeated else "no_pointing",
                "",
                0,
                math.nan,
                math.nan,
            )
            if not repeated:
                self._commanded = pointing
        else:
            if self._holding:
                self.log.event(t, "resume", "input again")
            self._holding = False
            dist = float(np.linalg.norm(pointing - pose.position_mm))
            vel = np.array([inp.dx, inp.dy]) if inp.present else np.zeros(2)
            d_img = self.speed * vel / (self.cfg.track.rate_hz * max(dist, 1e-6))
            self._commanded = self._ray_hit(pose.position_mm, rot, d_img)
            aim = self._ray_hit(pose.position_mm, rot, d_img / self.gain)
            if not np.all(np.isfinite(aim)):
                aim = pointing
            res = self.controller.step(loop.u, pose.position_mm, pose.axis, aim)
            command = res.u_command
            status, qp, nn, fov, cond = res.status, res.qp_status, res.n_neighbours, res.fov_deg_used, res.cond
        step_s = time.perf_counter() - t_c
        command = loop.send(command)
        self.log.step(
            t,
            target,
            pointing,
            true_pointing,
            pose,
            state,
            command,
            status=status,
            qp_status=qp,
            n_neighbours=nn,
            fov_deg=fov,
            jacobian_cond=cond,
            step_seconds=step_s,
        )
        loop.publish(t, pose, target, pointing, state.measured_kpa)
        self._record(inp, rot)
        if not dead:  # the supervisor watches the operator's commands, not a held robot
            loop.monitor.error(t, float(np.linalg.norm(pointing - target)))
        return True

    def _record(self, inp, rot) -> None:
        """The step's input and camera axes into /teleop."""
        self.record.input.append((inp.dx, inp.dy) if inp.present else (math.nan, math.nan))
        self.record.camera_x.append(rot[:, 0])
        self.record.camera_y.append(rot[:, 1])

    def run_state(self, t: float, pump_state=None):
        """The operator's status strip now (:class:`softnav.view.status.RunState`): the host's
        events so far (armed, vented, a refused tracker), the last command against the
        ceiling, the freshness of the last reading; the pump's own ``armed`` and latched
        ``fault`` from ``pump_state`` (its last STATE) where given."""
        from softnav.plant.protocol import FaultCode
        from softnav.view.status import event_table, run_state

        fresh = getattr(self.loop, "_fresh", True)
        st = run_state(
            event_table(self.log.host_events), t, self.loop.u, self.loop.u_max, "ok" if fresh else POSE_REPEATED
        )
        if pump_state is None:
            return st
        code = int(pump_state.fault)
        fault = "" if code == 0 else FaultCode(code).name if code in set(FaultCode) else f"fault code {code}"
        return replace(st, pump="armed" if pump_state.armed else "vented", fault=fault)

    def vent(self) -> None:
        """Vent the pump (as :meth:`ClosedLoop.vent`); the live window shows the final state."""
        self.loop.vent()
        if self.window is not None:
            final = self.run_state(math.inf)  # the vent and a refused reading are in the host's events
            if self._pump_state is not None:
                final = replace(final, fault=self.run_state(math.inf, self._pump_state).fault)
            self.window.show_state(final)


def run_teleop(tl: TeleopLoop, n_steps: int, progress: bool) -> tuple[str, str]:
    """Run up to ``n_steps`` steps (or to the end of a script); return (status, message). Device errors and
    refused tracker readings end the run (as in :func:`softnav.control.loop.run_steps`), a lost
    input ends it with ``input_lost``."""
    from softnav.control.loop import PoseFault, _progress
    from softnav.plant.clients import DeviceRefusedError, DeviceResetError, LinkError

    bar = _progress(progress, n_steps)
    try:
        tl.start()
        done = 0
        for k in range(n_steps):
            if not tl.step(k):
                break
            done += 1
            bar.advance()
        return "completed", f"{done} steps"
    except KeyboardInterrupt:
        return "interrupted", f"interrupted after {len(tl.log.rows['time_s'])} steps"
    except InputLost as exc:
        tl.log.event(tl.loop.clock() - tl.loop.t0, "input_lost", str(exc))
        return "input_lost", str(exc)
    except PoseFault as exc:
        tl.log.event(tl.loop.clock() - tl.loop.t0, exc.status, str(exc))
        return exc.status, str(exc)
    except (DeviceRefusedError, DeviceResetError, LinkError) as exc:
        status = "fault" if isinstance(exc, DeviceRefusedError) else "device_reset"
        return ("link_error" if isinstance(exc, LinkError) else status), str(exc)
    finally:
        bar.close()


# ----------------------------------------------------------------------------- live devices


def _pygame(what: str):
    import os

    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no banner on stdout
    return require("pygame", "teleop", what)


class GamepadInput:
    """The first SDL joystick (pygame): axes 0 and 1 (stick up = +y), the dead-man button
    ``teleop.deadman_button`` must be held; an unplugged pad raises :class:`InputLost`."""

    name = "gamepad"

    def __init__(self, deadman_button: int = 0, deadzone: float = 0.08) -> None:
        import os

        if not os.environ.get("DISPLAY"):
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # joystick events need no screen
        pg = _pygame("--input gamepad")
        pg.display.init()  # the event queue; not pg.init(), which also opens the audio device
        pg.joystick.init()
        if pg.joystick.get_count() == 0:
            raise InputError("--input gamepad: no gamepad / joystick connected")
        self.pg, self.js = pg, pg.joystick.Joystick(0)
        self.js.init()
        self.button, self.deadzone = deadman_button, deadzone

    def poll(self, t: float) -> Deflection:
        for ev in self.pg.event.get():
            if ev.type == getattr(self.pg, "JOYDEVICEREMOVED", -1):
                raise InputLost("gamepad disconnected")
        dx, dy = self.js.get_axis(0), -self.js.get_axis(1)
        dx, dy = (0.0 if abs(v) < self.deadzone else float(np.clip(v, -1, 1)) for v in (dx, dy))
        held = self.button < self.js.get_numbuttons() and bool(self.js.get_button(self.button))
        return Deflection(dx, dy, present=True, enabled=held)

    def close(self) -> None:
        self.pg.joystick.quit()


class LiveWindow:
    """A pygame window showing the virtual camera view (ray-cast cavity, the pointing
    cross, the commanded direction) under the status strip (armed / vented, a latched
    fault, the chambers at the ceiling, the tracker: :mod:`softnav.view.status`); arrow
    keys are the ``keyboard`` input. Closing the window raises :class:`InputLost`."""

    name = "keyboard"

    def __init__(self, cfg, cavity, size_px: int = 480) -> None:
        pg = _pygame("the live window (and --input keyboard)")
        pg.display.init()
        self.pg, self.cfg, self.cavity, self.size = pg, cfg, cavity, size_px
        self.screen = pg.display.set_mode((size_px, size_px))
        pg.display.set_caption("softnav teleop: virtual camera (arrows / stick; close to stop)")
        self.period = 1.0 / cfg.teleop.window_hz
        self._drawn = -1e9
        pg.font.init()
        self.font = pg.font.Font(None, max(14, size_px // 24))
        self._keys = (0.0, 0.0, False)

    def _events(self) -> None:
        pg = self.pg
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                raise InputLost("window closed")
        k = pg.key.get_pressed()
        dx = float(k[pg.K_RIGHT]) - float(k[pg.K_LEFT])
        dy = float(k[pg.K_UP]) - float(k[pg.K_DOWN])
        self._keys = (dx, dy, bool(dx or dy))

    def poll(self, t: float) -> Deflection:
        self._events()
        dx, dy, any_key = self._keys
        return Deflection(dx, dy, present=any_key)

    def _strip(self, state) -> None:
        """The status strip in the top left corner: one line a piece, on its level's colour."""
        from softnav.view.status import LEVEL_COLOURS

        y = 4
        for words, level in state.pieces():
            text = self.font.render(words, True, (255, 255, 255))
            w, h = text.get_size()
            self.pg.draw.rect(self.screen, self.pg.Color(LEVEL_COLOURS[level]), (4, y, w + 8, h + 4))
            self.screen.blit(text, (8, y + 2))
            y += h + 7

    def show_state(self, state) -> None:
        """Redraw the status strip alone (the final state, after the vent); a window already
        gone is left alone."""
        try:
            self._strip(state)
            self.pg.display.flip()
        except self.pg.error:
            pass

    def update(self, t: float, pose, pointing, inp: Deflection, state=None) -> None:
        """Draw the camera view at the pose, the commanded direction of ``inp`` and the
        status strip of ``state`` (a :class:`softnav.view.status.RunState`; None: none), at
        most ``teleop.window_hz`` times a second."""
        from softnav.view.scene import Shot, cast_image

        self._events()
        if t - self._drawn < self.period:
            return
        self._drawn = t
        shot = Shot.from_pose(pose.position_mm, pose.axis)
        e = math.tan(math.radians(self.cfg.view.camera_half_angle_deg))
        n = self.cfg.view.camera_pixels
        img = np.zeros((n, n, 3)) if shot is None else cast_image(self.cavity, shot, e, n, self.cfg.view.grid_mm)
        surf = self.pg.surfarray.make_surface((255 * img).astype(np.uint8).swapaxes(0, 1))
        self.screen.blit(self.pg.transform.smoothscale(surf, (self.size, self.size)), (0, 0))
        c = self.size // 2
        self.pg.draw.line(self.screen, (255, 225, 0), (c - 10, c), (c + 10, c), 2)
        self.pg.draw.line(self.screen, (255, 225, 0), (c, c - 10), (c, c + 10), 2)
        if inp.present:
            end = (int(c + 60 * inp.dx), int(c - 60 * inp.dy))
            self.pg.draw.line(self.screen, (0, 90, 255), (c, c), end, 3)
        if state is not None:
            self._strip(state)
        self.pg.display.flip()

    def close(self) -> None:
        self.pg.display.quit()
