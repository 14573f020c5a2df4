"""The lab's devices end to end over loopback TCP with the real pyigtl server and client:
`softnav pump-sim --igtl-port A` serves the simulated tracker as PLUS would, `softnav track
--tracker igtl://127.0.0.1:A --publish-igtl B` tracks with it, and a separate pyigtl client
on B receives TipToTracker at the loop rate, matching the log."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.io import schema
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP
from softnav.stages.base import RunContext

pyigtl = pytest.importorskip("pyigtl")

RATE_HZ = 50.0
STEPS = 150


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def files(tmp_path_factory, ci_config):
    d = tmp_path_factory.mktemp("igtl")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 15))
    schema.write_sweep(d / "truth.h5", pcc_sweep_data(ci_config.robot.u_max_kpa, 21, bend_rad_per_kpa=2.2 / 66.0))
    LOOKUP.run(ci_config, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    return d


def _config_file(ci_config, path, steps: int):
    import yaml

    c = ci_config
    cfg = c.model_copy(
        update={
            "track": c.track.model_copy(update={"rate_hz": RATE_HZ, "max_steps": steps}),
            "trajectory": c.trajectory.model_copy(
                update={"kind": "figure_eight", "points_per_loop": 300, "loops": 1, "size_deg": 40.0, "size_mm": None}
            ),
            "controller": c.controller.model_copy(update={"gain": 1.0}),
        }
    )
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    return path


class Collector:
    """A pyigtl client polling the newest TipToTracker (pyigtl keeps one per device)."""

    def __init__(self, port: int) -> None:
        self.client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        self.messages: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.client.wait_for_message("TipToTracker", timeout=0.001)
            if msg is not None:
                self.messages.append((msg.timestamp, np.asarray(msg.matrix, float)))
            time.sleep(0.001)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.client.stop()


@pytest.mark.slow
def test_track_over_pump_sim_igtl_and_publish_to_a_client(files, ci_config, tmp_path):
    from softnav.cli import app

    cfg_file = _config_file(ci_config, tmp_path / "cfg.yaml", STEPS)
    a, b = free_port(), free_port()
    proc = subprocess.Popen(
        [
            *(sys.executable, "-c", "from softnav.cli import app; app(prog_name='softnav')", "pump-sim", str(cfg_file)),
            *("--truth", str(files / "truth.h5"), "--igtl-port", str(a)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    collector = None
    try:
        pty = proc.stdout.readline().strip()
        assert pty.startswith("/dev/"), (pty, proc.stderr.read() if proc.poll() is not None else "")
        collector = Collector(b)
        out = tmp_path / "t.h5"
        args = ["track", str(cfg_file), "--lookup", str(files / "lookup.h5"), "--port", pty]
        args += ["--tracker", f"igtl://127.0.0.1:{a}", "--publish-igtl", str(b), "-o", str(out), "--no-progress"]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
        time.sleep(0.1)
    finally:
        if collector is not None:
            collector.close()
        proc.terminate()
        proc.wait(10)
    data = schema.read_track(out)
    s, at = data.steps, data.attrs
    assert at["status"] == "completed" and data.n_steps == STEPS
    # the usual accuracy (tests/integration/test_track.py: RMS < 3 mm, max < 15 mm after the start-up)
    err = s["error_mm"][10:]
    assert np.all(np.isfinite(err))
    assert float(np.sqrt(np.mean(err**2))) < 3.0 and float(err.max()) < 15.0
    # the pose came over OpenIGTLink: the igtl source's figures are in the log
    assert at["tracker_source"] == "igtl" and at["tracker_refused"] == 0
    assert at["tracker_readings"] >= 0.9 * STEPS and np.isfinite(at["tracker_latency_median_ms"])
    assert at["pose_age_max_ms"] < 1e3 * ci_config.track.clock_tolerance_s  # never stale
    # the client on B: TipToTracker at the loop rate, each one a logged tip position
    got = collector.messages
    assert len(got) >= 0.9 * STEPS, (len(got), at.get("publish_sent"))
    logged, times = np.asarray(s["tip_position_mm"]), np.asarray(s["time_s"])
    rows: list[int] = []
    for _, T in got:  # the first logged row after the last one matched with this position
        close = np.flatnonzero(np.linalg.norm(logged - T[:3, 3], axis=1) < 1e-3)  # float32 on the wire
        later = close[close > (rows[-1] if rows else -1)]
        assert later.size, T[:3, 3]
        assert np.linalg.norm(T[:3, 2]) == pytest.approx(1.0, abs=1e-5)
        rows.append(int(later[0]))
    # one message per step, stamped with the step's time: the intervals are the log's (the
    # loop rate, whatever a loaded machine made of it)
    stamps = np.array([m[0] for m in got])
    np.testing.assert_allclose(np.diff(stamps), np.diff(times[rows]), atol=1e-3)
    assert np.median(np.diff(stamps)) == pytest.approx(np.median(np.diff(times)), abs=2e-3)
    assert at["publish_bodies"] >= 10 * data.n_steps / RATE_HZ * 0.9  # >= 10 Hz


@pytest.mark.slow
def test_teleop_publishes_to_a_client(files, ci_config, tmp_path):
    """teleop --publish-igtl: the same messages, one TipToTracker per logged step."""
    from softnav.stages import TELEOP
    from softnav.stages.teleop import TeleopOptions

    script = tmp_path / "right.csv"
    script.write_text("time_s,dx,dy\n0,1,0\n1,0,0\n")
    b = free_port()
    collector = Collector(b)
    try:
        opts = TeleopOptions(source=str(script), window=False, publish_igtl=b)
        cfg = ci_config.model_copy(update={"track": ci_config.track.model_copy(update={"rate_hz": RATE_HZ})})
        out = tmp_path / "teleop.h5"
        info = TELEOP.run(
            cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext(options=opts)
        )
        time.sleep(0.1)
    finally:
        collector.close()
    data = schema.read_teleop(out)
    s, at = data.track.steps, data.track.attrs
    assert info.status == "completed" and at["publish_offered"] == data.track.n_steps
    assert at["tracker_source"] == "rig" and np.isfinite(at["pose_age_median_ms"])
    assert len(collector.messages) >= 0.9 * data.track.n_steps
    logged = np.asarray(s["tip_position_mm"])
    for _, T in collector.messages:
        assert np.min(np.linalg.norm(logged - T[:3, 3], axis=1)) < 1e-3
