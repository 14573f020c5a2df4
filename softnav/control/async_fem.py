"""The paper's "online FEM" (Sec. V, VI) as a baseline: the full FEM model solved in a
background process at whatever rate it reaches, its exact tip sensitivities feeding the
controller's Jacobian asynchronously (``controller.jacobian: fem_async``).

The control loop never waits for the FEM. Each control step posts the current chamber
pressures (the newest request replaces any older one still queued) and takes the newest
finished result, however old: the FEM process solves the model warm-started from its
previous equilibrium (tangent predictor dU/du (u - u0), one load increment, Newton with
cut-back; from rest if that fails), then the sensitivities d(tip)/du on the converged
tangent (:meth:`softnav.fem.solve.Newton.sensitivity`), and sends them back. Until the
first result arrives (the first solve starts from rest), the controller uses the table's
sensitivities, as ``jacobian: analytic`` does. The staleness this costs is measured:
``stats()`` gives the number of updates, their rate, the mean solve time and the mean
distance (kPa) between the pressures a Jacobian was computed at and those it was used at.

The process is spawned with one MKL/OpenMP thread (the same environment rule as the sweep
workers, :mod:`softnav.sweep.executors`), and is stopped by :meth:`close` (a context
manager), also when the loop aborts.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from softnav.config import Config
from softnav.sweep.executors import start_solver_process, stop_solver_process

__all__ = ["AsyncFemSensitivities"]

log = logging.getLogger(__name__)


def _serve(conn, config_json: str) -> None:  # pragma: no cover - runs in the spawned process
    """The FEM process: solve the newest requested pressures, warm-started, until told to stop."""
    from softnav.config import Config
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, reset_to_rest
    from softnav.mesh.build import build_mesh
    from softnav.sweep.executors import lower_priority, newest_request

    lower_priority()  # the loop and the device tick come first
    cfg = Config.model_validate_json(config_json)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    newton = Newton(model)
    warm = False
    conn.send(("ready", None))
    while (msg := newest_request(conn)) is not None:
        u = np.clip(np.asarray(msg, float), 0.0, cfg.robot.u_max_kpa)
        t0 = time.perf_counter()
        res = None
        if warm:
            dU = getattr(newton, "dU_dp", None)
            if dU is not None:
                model.advance(dU @ (u - newton.p_kpa))  # tangent predictor, as in the sweep
            res = newton.solve(u, increments=1, with_sensitivity=True)
        if res is None or not res.converged:
            reset_to_rest(model)
            newton.p_kpa, newton.gscale = np.zeros_like(u), 0.0
            res = newton.solve(u, increments=cfg.solver.increments, with_sensitivity=True)
        warm = bool(res.converged)
        if not res.converged:
            reset_to_rest(model)
            newton.p_kpa, newton.gscale = np.zeros_like(u), 0.0
            conn.send(("failed", (u, res.message)))
            continue
        conn.send(("result", (u, res.dpos_du, res.daxis_du, time.perf_counter() - t0)))


class AsyncFemSensitivities:
    """``provider(u) -> (dpos_du (3, N), daxis_du (3, N)) | None``: the newest exact FEM
    sensitivities (robot frame), after posting ``u`` as the next pressures to solve.

    None until the first solve has finished. Use as a context manager (or call
    :meth:`close`)."""

    def __init__(self, cfg: Config, start_timeout_s: float = 120.0) -> None:
        data = {"name": cfg.name, "robot": cfg.robot, "solver": cfg.solver}
        config_json = Config.model_validate(data).model_dump_json()
        self._proc, self._conn, _ = start_solver_process(  # its first message: "ready"
            _serve, (config_json,), "softnav-fem-async", "the FEM process", start_timeout_s
        )
        self._latest: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._busy = False
        self._updates, self._failures, self._solve_s = 0, 0, 0.0
        self._lag: list[float] = []
        self._prime_s = 0.0
        self._t0 = time.perf_counter()

    def prime(self, u: np.ndarray, timeout_s: float = 120.0) -> None:
        """Solve ``u`` (N,) kPa, the run's start, before the loop and wait for it: the process
        then holds that equilibrium and the loop's first request is a warm one-increment solve
        instead of a solve from rest (on the 20-node ci mesh: 25 Newton iterations, ~5 s idle
        and more than the 11 s of tests/integration/test_async_fem.py's closed loop on a busy
        machine). Its result is not served (the loop's first steps take the table's
        sensitivities until a result at its own pressures arrives) nor counted in ``updates``."""
        self._collect()
        t0 = time.perf_counter()
        if not self._busy:
            self._conn.send(np.asarray(u, float).tolist())
        self._busy = True
        if not self._conn.poll(timeout_s):
            raise RuntimeError(f"fem_async: the FEM process gave no result within {timeout_s} s")
        kind, payload = self._conn.recv()
        self._busy = False
        if kind != "result":
            self._failures += 1
            log.warning("fem_async: the FEM did not converge at %s kPa (%s)", payload[0].tolist(), payload[1])
        self._prime_s = time.perf_counter() - t0

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Post ``u`` (N,) kPa to the FEM process; the newest finished sensitivities, or None."""
        self._collect()
        if not self._busy:  # one request in flight: the process always solves the newest state
            self._conn.send(np.asarray(u, float).tolist())
            self._busy = True
        if self._latest is None:
            return None
        at, dpos, daxis = self._latest
        self._lag.append(float(np.linalg.norm(np.asarray(u, float) - at)))
        return dpos, daxis

    def _collect(self) -> None:
        while self._conn.poll():
            kind, payload = self._conn.recv()
            self._busy = False
            if kind == "result":
                u, dpos, daxis, seconds = payload
                self._latest = (np.asarray(u), np.asarray(dpos), np.asarray(daxis))
                self._updates += 1
                self._solve_s += seconds
            else:
                self._failures += 1
                log.warning("fem_async: the FEM did not converge at %s kPa (%s)", payload[0].tolist(), payload[1])

    def stats(self) -> dict[str, Any]:
        """Updates, their rate (Hz over the provider's life), mean solve time, failures, the
        mean distance in kPa between a Jacobian's pressures and the pressures it served, and
        the seconds :meth:`prime` waited."""
        wall = max(time.perf_counter() - self._t0, 1e-9)
        return {
            "updates": self._updates,
            "rate_hz": self._updates / wall,
            "mean_solve_s": self._solve_s / max(self._updates, 1),
            "failures": self._failures,
            "mean_lag_kpa": float(np.mean(self._lag)) if self._lag else float("nan"),
            "prime_s": self._prime_s,
        }

    def close(self) -> None:
        """Stop the FEM process."""
        proc, self._proc = self._proc, None
        if proc is not None:
            stop_solver_process(proc, self._conn)

    def __enter__(self) -> "AsyncFemSensitivities":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
