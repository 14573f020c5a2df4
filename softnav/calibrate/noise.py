"""The calibration's noise model: the tracker's white noise plus the model's own error.

A model that is not the robot (a coarser discretisation, another material law, a
sensor zero error it does not have) leaves residuals that vary smoothly over the
pressure workspace: neighbouring probe points share them. Treating them as independent
noise, even rescaled by the residual variance (the Birge ratio), counts every point as
new information about the parameters and reports a std several times too small. Here the
weighted residual of channel c (tip position x, y, z, then axis x, y, z) at probe point i
is modelled as

    e_ic = w_ic + delta_c(p_i),  w_ic ~ N(0, s_g^2),
    delta_c ~ GP(0, tau_g^2 exp(-|p - p'|^2 / (2 l^2))),

with one (s, tau) for the position channels and one for the axis channels (g), and one
length scale l in pressure (scaled by u_max): the model-form discrepancy of Kennedy &
O'Hagan (2001, J. R. Stat. Soc. B 63), as a Gaussian process over the probe's pressures.
The five hyperparameters are estimated by restricted maximum likelihood (REML, Patterson &
Thompson 1971) on the residuals of the least-squares fit, with the fit's Jacobian as the
fixed effects (so the residual's loss of the directions the parameters absorbed is
accounted for). The fit is then repeated as generalised least squares, the residuals
whitened by the Cholesky factor of the covariance: the parameters' std is what the
discrepancy's correlated part allows, not what 6 m independent numbers would.

Pure functions of arrays; :mod:`softnav.calibrate.fit` uses them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NoiseModel", "fit_noise"]

#: channels per probe point (position x, y, z; axis x, y, z) and their group (0 position, 1 axis)
CHANNELS = 6
GROUP = np.array([0, 0, 0, 1, 1, 1])
#: bounds of the length scale, in pressure / u_max: from a tenth of the workspace to twice it
LENGTH_BOUNDS = (0.05, 2.0)


@dataclass(frozen=True)
class NoiseModel:
    """Variances of the weighted residuals (dimensionless: residual / sigma):
    ``white`` (2,) the independent part and ``discrepancy`` (2,) the correlated part, each
    for (position, axis); ``length`` the discrepancy's length scale in pressure / u_max."""

    white: tuple[float, float]
    discrepancy: tuple[float, float]
    length: float

    def covariance(self, u: np.ndarray) -> np.ndarray:
        """(6 m, 6 m) covariance of the residual vector (point-major, channel-minor) at the
        scaled pressures ``u`` (m, N)."""
        K = kernel(u, self.length)
        s2 = np.asarray(self.white)[GROUP]
        t2 = np.asarray(self.discrepancy)[GROUP]
        return np.kron(K, np.diag(t2)) + np.kron(np.eye(len(K)), np.diag(s2))

    def whitener(self, u: np.ndarray) -> np.ndarray:
        """(6 m, 6 m) W with W^T W = covariance^-1: per channel diag(d)^-1/2 Q^T, where
        K = Q diag(lambda) Q^T and d = s^2 + tau^2 lambda."""
        lam, Q = _eig(kernel(u, self.length))
        m = len(lam)
        W = np.zeros((CHANNELS * m, CHANNELS * m))
        for c in range(CHANNELS):
            g = GROUP[c]
            d = self.white[g] + self.discrepancy[g] * lam
            W[c::CHANNELS, c::CHANNELS] = Q.T / np.sqrt(d)[:, None]
        return W


def kernel(u: np.ndarray, length: float) -> np.ndarray:
    """(m, m) squared-exponential correlation of the scaled pressures ``u`` (m, N)."""
    u = np.asarray(u, float)
    d2 = np.sum((u[:, None, :] - u[None, :, :]) ** 2, axis=2)
    return np.exp(-0.5 * d2 / length**2)


def _eig(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lam, Q = np.linalg.eigh(K)
    return np.clip(lam, 0.0, None), Q


def _reml(theta: np.ndarray, r: np.ndarray, J: np.ndarray, u: np.ndarray, cache: dict) -> float:
    """Negative restricted log-likelihood (up to a constant) of the residuals ``r`` with the
    fixed effects ``J`` under the noise model exp(theta) (white p, disc p, white a, disc a,
    l). The channels are independent given the kernel K = Q diag(lambda) Q^T, so each
    channel's covariance s^2 I + tau^2 K is diagonal in Q's basis (one eigendecomposition
    per length scale, cached)."""
    e = np.exp(theta)
    key = float(theta[4])
    if key not in cache:
        lam, Q = _eig(kernel(u, e[4]))
        m = len(lam)
        rc = r.reshape(m, CHANNELS)
        Jc = J.reshape(m, CHANNELS, -1)
        cache.clear()  # one length scale at a time (L-BFGS-B moves it in every step)
        cache[key] = (lam, Q.T @ rc, np.einsum("ji,jcn->icn", Q, Jc))
    lam, a, B = cache[key]
    logdet, quad_r = 0.0, 0.0
    n = B.shape[2]
    F, g = np.zeros((n, n)), np.zeros(n)
    for c in range(CHANNELS):
        k = GROUP[c]
        d = e[2 * k] + e[2 * k + 1] * lam
        logdet += float(np.sum(np.log(d)))
        quad_r += float(np.sum(a[:, c] ** 2 / d))
        Bc = B[:, c, :]
        F += Bc.T @ (Bc / d[:, None])
        g += Bc.T @ (a[:, c] / d)
    F += 1e-10 * max(np.trace(F) / max(n, 1), 1e-300) * np.eye(n)
    try:
        Lf = np.linalg.cholesky(F)
    except np.linalg.LinAlgError:
        return 1e30
    h = np.linalg.solve(Lf, g)
    return float(0.5 * logdet + np.sum(np.log(np.diag(Lf))) + 0.5 * (quad_r - h @ h))


def fit_noise(r: np.ndarray, J: np.ndarray, u: np.ndarray) -> NoiseModel:
    """The REML noise model of the weighted residuals.

    Parameters
    ----------
    r : (6 m,) float
        Weighted residuals of the least-squares fit (point-major, channel-minor).
    J : (6 m, n) float
        Their Jacobian with respect to the free parameters (the fixed effects).
    u : (m, N) float
        The probe points' pressures scaled by u_max.
    """
    from scipy.optimize import minimize

    r, J, u = np.asarray(r, float), np.asarray(J, float), np.asarray(u, float)
    m = len(u)
    if r.shape != (CHANNELS * m,) or J.shape[0] != CHANNELS * m:
        raise ValueError(f"r must be (6 m,) and J (6 m, n) for m = {m} points, got {r.shape}, {J.shape}")
    v = np.mean(r.reshape(m, CHANNELS) ** 2, axis=0)
    vp, va = max(float(v[:3].mean()), 1e-12), max(float(v[3:].mean()), 1e-12)
    bounds = [(np.log(vp) - 18, np.log(vp) + 3)] * 2 + [(np.log(va) - 18, np.log(va) + 3)] * 2
    bounds.append(tuple(np.log(LENGTH_BOUNDS)))
    # a few starts in the length scale: the likelihood in l can have two modes
    starts = [np.log([0.5 * vp, 0.5 * vp, 0.5 * va, 0.5 * va, length]) for length in (0.15, 0.4, 1.0)]
    sols = [minimize(_reml, x0, (r, J, u, {}), "L-BFGS-B", bounds=bounds) for x0 in starts]
    e = np.exp(min(sols, key=lambda s: s.fun).x)
    return NoiseModel((float(e[0]), float(e[2])), (float(e[1]), float(e[3])), float(e[4]))
