"""Rate-independent hysteresis: the play (backlash) operator on chamber pressure.

The body of a silicone robot lags its chamber pressure: after a reversal the
pressure must travel through a dead band before the body moves again. The play
operator of half-width ``r`` models exactly that,

    q_new = clip(q_old, p - r, p + r),

so the "effective" pressure ``q`` that bends the body stays within ``r`` of the
true pressure ``p`` and only moves when ``p`` pushes it. A full loop between
two levels traces a parallelogram of width ``2 r`` (the configured band
``hysteresis_kpa``) in the ``(p, q)`` plane.
"""

from __future__ import annotations

import math
import threading

import numpy as np

__all__ = ["PlayHysteresis", "play"]


def play(q: np.ndarray, p: np.ndarray, half_band: float) -> np.ndarray:
    """One update of the play operator: ``q`` (n,) pulled to within ``half_band`` of ``p`` (n,)."""
    return np.clip(q, p - half_band, p + half_band)


class PlayHysteresis:
    """Stateful play operator on n chamber pressures (thread-safe).

    Parameters
    ----------
    n_chambers : int
    band_kpa : float
        Full width of the band (2 r); 0 makes the operator the identity.
    """

    def __init__(self, n_chambers: int, band_kpa: float) -> None:
        if not (math.isfinite(band_kpa) and band_kpa >= 0):
            raise ValueError(f"band_kpa must be finite and >= 0, got {band_kpa}")
        self.n_chambers = int(n_chambers)
        self.half_band = 0.5 * float(band_kpa)
        self._q = np.zeros(self.n_chambers)
        self._lock = threading.Lock()

    @property
    def output(self) -> np.ndarray:
        """Effective pressures (n,) kPa."""
        with self._lock:
            return self._q.copy()

    def update(self, p: np.ndarray) -> np.ndarray:
        """Feed the true pressures ``p`` (n,) kPa; return the effective pressures."""
        p = np.asarray(p, dtype=float)
        if p.shape != (self.n_chambers,):
            raise ValueError(f"p must have shape ({self.n_chambers},), got {p.shape}")
        with self._lock:
            self._q = play(self._q, p, self.half_band)
            return self._q.copy()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Restart from ``q`` (default 0: a vented, relaxed body)."""
        with self._lock:
            self._q = np.zeros(self.n_chambers) if q is None else np.array(q, dtype=float)
