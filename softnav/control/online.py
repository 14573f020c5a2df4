"""The online Jacobian (``controller.jacobian: online``): the reduced model of the
controller's own sweep (rom.h5, softnav.rom) solved at every control step.

At each step the controller asks for the tip sensitivities at the current chamber pressures
``u``; :class:`OnlineRomSensitivities` solves the reduced model there, warm-started from the
previous step's state (:class:`softnav.rom.model.ReducedNewton`: tangent predictor, one
load step, cut-back), and returns its exact sensitivities ``dpos_du, daxis_du`` (robot
frame). The controller projects them into the virtual camera frame exactly as
``jacobian: analytic`` projects the sweep's interpolated sensitivities
(:func:`softnav.control.jacobian.analytic_jacobian`): no table neighbours are used.

A step whose reduced solve fails keeps the last good sensitivities (and the next solve
starts from rest); before any success it returns None and the controller falls back to the
table's sensitivities (when the table has them). ``stats()`` gives the solve times.

That synchronous solve serves the fake-clock runs. A real-time run uses
:class:`BudgetedRomSensitivities`: the same solve in a process of its own, each step
waiting at most ``controller.online_budget_s`` for it (the local model's slow solves, box
entries and Newton cycling near the rings' band, once held the control thread past the
pump's watchdog; docs/rom.md).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

__all__ = ["BudgetedRomSensitivities", "OnlineRomSensitivities"]

log = logging.getLogger(__name__)


class OnlineRomSensitivities:
    """``provider(u) -> (dpos_du (3, N), daxis_du (3, N)) | None`` from a reduced solve at ``u``.

    Parameters
    ----------
    rom : softnav.rom.model.ReducedModel
    solver : softnav.config.Solver
        Newton tolerances (the controller's config).
    """

    def __init__(self, rom, solver) -> None:
        self.rom, self.solver = rom, solver
        self._newton = rom.newton(solver)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._solve_s: list[float] = []
        self._iterations: list[int] = []
        self._failures = 0
        rest = self._newton.solve(np.zeros(rom.n_chambers))  # the warm start of the first step
        if not rest.converged:
            raise ValueError(f"the reduced model does not converge at rest (0 kPa): {rest.message}")

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Sensitivities at ``u`` (N,) kPa from a reduced solve, or None if it does not converge."""
        u = np.asarray(u, float)
        if u.shape != (self.rom.n_chambers,):
            raise ValueError(f"u must have shape ({self.rom.n_chambers},), got {u.shape}")
        t0 = time.perf_counter()
        res = self._newton.solve(u, with_sensitivity=True)
        self._solve_s.append(time.perf_counter() - t0)
        self._iterations.append(int(res.newton_iterations))
        if not res.converged or res.dpos_du is None or res.daxis_du is None:
            self._failures += 1
            log.warning("online Jacobian: no reduced equilibrium at %s kPa (%s)", u.tolist(), res.message)
            self._newton.reset()  # the next step starts from rest
            return self._last
        self._last = (res.dpos_du, res.daxis_du)
        return self._last

    def stats(self) -> dict[str, Any]:
        """Solves, their wall time (median, p95, max, ms), mean Newton iterations, failures."""
        t = np.asarray(self._solve_s) * 1e3
        if t.size == 0:
            nan = float("nan")
            return {"solves": 0, "solve_median_ms": nan, "solve_p95_ms": nan, "solve_max_ms": nan,
                    "mean_iterations": nan, "failures": 0}  # fmt: skip
        return {
            "solves": int(t.size),
            "solve_median_ms": float(np.median(t)),
            "solve_p95_ms": float(np.percentile(t, 95)),
            "solve_max_ms": float(t.max()),
            "mean_iterations": float(np.mean(self._iterations)),
            "failures": self._failures,
        }


def _serve(conn, config_json: str, rom_path: str) -> None:  # pragma: no cover - the spawned process
    """The online model's process: solve the newest requested pressures, warm-started (a
    failed solve resets, so the next one starts cold from the nearest lattice corner or
    rest), until told to stop."""
    from pathlib import Path

    from softnav.config import Config
    from softnav.rom.load import load_rom
    from softnav.sweep.executors import lower_priority, newest_request

    lower_priority()  # the loop and the device tick come first
    cfg = Config.model_validate_json(config_json)
    rom, _, _ = load_rom(cfg, Path(rom_path))
    newton = rom.newton(cfg.solver)
    rest = newton.solve(np.zeros(rom.n_chambers))
    conn.send(("ready", None, None, None, 0.0, 0) if rest.converged else ("failed", None, rest.message, None, 0.0, 0))
    while (msg := newest_request(conn)) is not None:
        u = np.asarray(msg, float)
        t0 = time.perf_counter()
        res = newton.solve(u, with_sensitivity=True)
        seconds = time.perf_counter() - t0
        if not res.converged or res.dpos_du is None or res.daxis_du is None:
            newton.reset()
            conn.send(("failed", u, res.message, None, seconds, int(res.newton_iterations)))
            continue
        conn.send(("result", u, res.dpos_du, res.daxis_du, seconds, int(res.newton_iterations)))


class BudgetedRomSensitivities:
    """The online Jacobian of a real-time run: the same reduced solve at the current
    pressures as :class:`OnlineRomSensitivities`, in a process of its own, with a deadline.

    Why: a synchronous solve holds the control thread for as long as Newton takes. On the
    paper robot's local model that was up to 246 ms while the approach
    phase stepped several kPa into boxes not yet built (a box model costs 48-111 ms), and
    the host missed the pump's 0.2 s watchdog (docs/rom.md). Here the control step posts
    ``u`` (the newest request replaces an older one not yet started) and waits at most
    ``budget_s`` for the solve at ``u``; when that solve finishes in time (the normal case:
    the warm figure-eight step is ~16 ms), the Jacobian is exactly the synchronous one.
    Past the deadline the step uses the newest finished sensitivities, computed at earlier
    pressures, and the late solve's result serves the next step. ``stats()`` measures how
    often that happened (``fresh_fraction``) and how far the stale ones lagged (kPa).

    Before the first result it returns None (the controller falls back to the table's
    sensitivities, as ``fem_async`` does), and so it does for the rest of the run if the
    solver process dies (``stats()["process_lost_at_step"]``; -1: it did not). The process
    is spawned with one BLAS thread and stopped by :meth:`close` (a context manager), also
    when the loop aborts.

    Parameters
    ----------
    config_json : str
        The controller's config (its ``robot``, ``solver`` and ``rom`` sections load rom.h5).
    rom_path : str
        The controller's rom.h5 (``softnav rom``).
    budget_s : float
        The longest a control step waits for the solve at its own pressures.
    """

    def __init__(self, config_json: str, rom_path: str, budget_s: float, start_timeout_s: float = 300.0) -> None:
        from softnav.sweep.executors import start_solver_process

        if not (np.isfinite(budget_s) and budget_s >= 0):
            raise ValueError(f"budget_s must be finite and >= 0, got {budget_s}")
        self.budget_s = float(budget_s)
        self._proc: Any = None
        self._proc, self._conn, first = start_solver_process(
            _serve, (config_json, rom_path), "softnav-online-rom", "the online model's process", start_timeout_s
        )
        kind, _, message, *_ = first
        if kind != "ready":
            self.close()
            raise ValueError(f"the reduced model does not converge at rest (0 kPa): {message}")
        self._latest: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._inflight: np.ndarray | None = None
        self._solve_s: list[float] = []
        self._iterations: list[int] = []
        self._wait_s: list[float] = []
        self._lag: list[float] = []
        self._calls, self._fresh, self._failures = 0, 0, 0
        self._lost_at: int | None = None  # the step at which the solver process was found gone

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Post ``u`` (N,) kPa and wait up to ``budget_s`` for its solve; the newest finished
        sensitivities, or None before the first one or once the process is gone."""
        u = np.asarray(u, float)
        t0 = time.perf_counter()
        deadline = t0 + self.budget_s
        self._calls += 1
        if self._lost_at is not None:
            return None
        try:
            while True:
                self._collect(0.0)
                if self._inflight is None and (self._latest is None or not np.array_equal(self._latest[0], u)):
                    self._conn.send(u.tolist())
                    self._inflight = u.copy()
                if self._latest is not None and np.array_equal(self._latest[0], u):
                    break
                left = deadline - time.perf_counter()
                if left <= 0 or not self._collect(left):
                    break
        except (EOFError, OSError) as exc:
            # the solver process is gone: from now on the controller takes the table's
            # sensitivities (None), not ones frozen at an old state; track.h5 records when
            self._lost_at = self._calls
            log.error("online Jacobian: the solver process is gone (%s); the table's sensitivities from now on", exc)
            return None
        self._wait_s.append(time.perf_counter() - t0)
        if self._latest is None:
            return None
        at, dpos, daxis = self._latest
        lag = float(np.linalg.norm(u - at))
        self._fresh += lag == 0.0
        self._lag.append(lag)
        return dpos, daxis

    def _collect(self, timeout: float) -> bool:
        """Take the finished results (waiting up to ``timeout`` s for one); True if any came."""
        got = False
        while self._conn.poll(timeout):
            kind, u, a, b, seconds, iterations = self._conn.recv()
            timeout, got = 0.0, True
            self._inflight = None
            self._solve_s.append(seconds)
            self._iterations.append(iterations)
            if kind == "result":
                self._latest = (np.asarray(u, float), np.asarray(a), np.asarray(b))
            else:
                self._failures += 1
                log.warning("online Jacobian: no reduced equilibrium at %s kPa (%s)", np.asarray(u).tolist(), a)
        return got

    def stats(self) -> dict[str, Any]:
        """Solves and their times where they ran (median, p95, max, ms), mean Newton
        iterations, failures; the control steps' waits (median, max, ms), the fraction of
        steps served the solve at their own pressures, and the stale ones' lag (kPa)."""
        t = np.asarray(self._solve_s) * 1e3
        w = np.asarray(self._wait_s) * 1e3
        lag = np.asarray(self._lag)
        stale = lag[lag > 0]

        def q(x, f) -> float:
            return float(f(x)) if x.size else float("nan")

        return {
            "solves": int(t.size),
            "solve_median_ms": q(t, np.median),
            "solve_p95_ms": q(t, lambda x: np.percentile(x, 95)),
            "solve_max_ms": q(t, np.max),
            "mean_iterations": q(np.asarray(self._iterations, float), np.mean),
            "failures": self._failures,
            "budget_ms": self.budget_s * 1e3,
            "wait_median_ms": q(w, np.median),
            "wait_max_ms": q(w, np.max),
            "fresh_fraction": self._fresh / self._calls if self._calls else float("nan"),
            "stale_lag_mean_kpa": q(stale, np.mean),
            "stale_lag_max_kpa": q(stale, np.max),
            "process_lost_at_step": -1 if self._lost_at is None else self._lost_at,
        }

    def close(self) -> None:
        """Stop the solver process."""
        from softnav.sweep.executors import stop_solver_process

        proc, self._proc = getattr(self, "_proc", None), None
        if proc is not None:
            stop_solver_process(proc, self._conn)

    def __enter__(self) -> "BudgetedRomSensitivities":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
