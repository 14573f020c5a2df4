"""The table's interpolant: tip pose and its sensitivities at any chamber pressures.

One map for every reader of a sweep's samples: the lookup's dense targets
(:mod:`softnav.stages.lookup`), the analytic Jacobian
(:func:`softnav.control.jacobian.interpolate_sensitivities`), the feedforward's forward map
(:class:`softnav.control.openloop.ModelPose`), the table plant
(:class:`softnav.plant.fem_plant.FemPlant`), the sweep's held-out error
(:mod:`softnav.sweep.holdout`) and ``softnav solve --table``.

Layout of the samples
---------------------
A sweep solves faces of the pressure box: sector ``k`` holds the pressures where only
chambers ``k`` and ``k+1`` are above the common pressure ``c`` of a layer (``c = 0`` the
paper's two-chamber grids; ``sweep.common_levels`` adds layers ``c > 0``). On each face the
samples form a tensor grid in ``(a, b) = (u_k - c, u_{k+1} - c)``.

An arbitrary ``u`` is split by the common-mode rule (:func:`split_common_mode`):
``u = m 1 + a e_k + b e_{k+1}`` with ``m = min(u)`` (N = 3 exactly; N > 3 neglects the
other residuals; N = 2: ``m = 0``).

Interpolation (``method``)
--------------------------
``"hermite"`` (default): on each face the bicubic Hermite patch of
:mod:`softnav.lookup.hermite` from the stored pose and its exact FEM sensitivities
(columns k and k+1), the twist estimated by finite differences of the sensitivities:
O(h^4) in the pose, O(h^3) in the sensitivities, exact on cubic polynomials. The
common-mode derivative ``g = dx/du . 1`` (the sum of the sensitivities) is interpolated by
the same patch with finite-difference slopes. Across the common mode: one layer, the
first-order rule ``x(r) + m g(r)``; several layers ``c_j <= m < c_j+1``, the cubic
Hermite in ``m`` of the two layers' values and ``g`` (so with layers the map is a
tricubic-type Hermite in (a, b, m)); above the top layer, or where the residual leaves
layer j+1's smaller face, the second-order Taylor step from layer j.
``"linear"``: bilinear on the faces (for comparison). ``"rbf"``: a cubic RBF of the face's
samples, the fallback for a face that is no complete tensor grid (a sweep with failed
points) or a table without sensitivities.

The sensitivities returned are the derivatives of the interpolant itself (consistent with
its pose), the tip axis renormalised: ``dn = (I - n n^T) dv / |v|``.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from softnav.lookup import hermite

__all__ = ["METHODS", "InterpolatedPose", "PoseMap", "resample", "split_common_mode"]

log = logging.getLogger(__name__)

#: interpolation methods of :class:`PoseMap` (module docstring)
METHODS = ("hermite", "linear", "rbf")
#: Two pressures closer than this (kPa) are the same grid point.
SAME_POINT_KPA = 1e-9
#: rows whose min(u) differ by less than this (kPa) are of one common-mode layer
LAYER_TOL_KPA = 1e-6


class InterpolatedPose(NamedTuple):
    """Tip position (3,) mm, unit axis (3,), and their sensitivities (3, N) mm/kPa, 1/kPa."""

    position_mm: np.ndarray
    axis: np.ndarray
    dpos_du: np.ndarray
    daxis_du: np.ndarray


def split_common_mode(u: np.ndarray) -> tuple[float, int, float, float]:
    """The common-mode rule: ``u`` (N,) -> (m, sector k, a, b) with ``u ~ m 1 + a e_k + b e_{k+1}``."""
    n = u.size
    m = float(u.min()) if n >= 3 else 0.0
    r = u - m
    k = int(np.argmax(r + np.roll(r, -1))) if n >= 3 else 0
    return m, k, float(r[k]), float(r[(k + 1) % n])


class _FaceValues(NamedTuple):
    """A face's interpolant at (a, b): pose x (6,), dx/da, dx/db, common-mode derivative g
    and its dg/da, dg/db."""

    x: np.ndarray
    xa: np.ndarray
    xb: np.ndarray
    g: np.ndarray
    ga: np.ndarray
    gb: np.ndarray


@dataclass
class _GridFace:
    """A face on a tensor grid: node data (na, nb, 12) = [pose, g], slopes and twist, and
    the cells' patches as monomial coefficients (:func:`softnav.lookup.hermite.coefficients`)."""

    a: np.ndarray
    b: np.ndarray
    f: np.ndarray
    fa: np.ndarray
    fb: np.ndarray
    fab: np.ndarray
    method: str
    n_samples: int

    def __post_init__(self) -> None:
        coef = hermite.coefficients(self.a, self.b, self.f, self.fa, self.fb, self.fab)
        self._coef_t = np.ascontiguousarray(np.swapaxes(coef, 3, 4))  # (cx, cy, 4, k, 4)
        self._a, self._b = self.a.tolist(), self.b.tolist()

    def __call__(self, a: float, b: float) -> _FaceValues:
        if self.method == "hermite":
            v, da, db = self._hermite(a, b)
        else:
            v, da, db = (x[0] for x in hermite.bilinear(self.a, self.b, self.f, np.array([a]), np.array([b])))
        return _FaceValues(v[:6], da[:6], db[:6], v[6:], da[6:], db[6:])

    def _hermite(self, a: float, b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One query of the cells' monomial patches (as hermite.evaluate, without its array
        overhead: the control loop calls this every step)."""
        i = min(max(bisect.bisect_right(self._a, a) - 1, 0), len(self._a) - 2)
        j = min(max(bisect.bisect_right(self._b, b) - 1, 0), len(self._b) - 2)
        ha, hb = self._a[i + 1] - self._a[i], self._b[j + 1] - self._b[j]
        t, s = (a - self._a[i]) / ha, (b - self._b[j]) / hb
        T = np.array([1.0, t, t * t, t * t * t])
        dT = np.array([0.0, 1.0, 2.0 * t, 3.0 * t * t]) / ha
        S = np.array([1.0, s, s * s, s * s * s])
        dS = np.array([0.0, 1.0, 2.0 * s, 3.0 * s * s]) / hb
        c = self._coef_t[i, j]  # (4, k, 4)
        cs, cds = c @ S, c @ dS  # (4, k)
        return T @ cs, dT @ cs, T @ cds


@dataclass
class _RbfFace:
    """A face of scattered samples: cubic RBF of [pose, g, dx/da, dx/db] (24 outputs)."""

    interp: Any  # scipy.interpolate.RBFInterpolator
    scale: float
    n_samples: int

    def __call__(self, a: float, b: float) -> _FaceValues:
        out = self.interp(np.array([[a, b]]) / self.scale)[0]
        zero = np.zeros(6)
        return _FaceValues(out[:6], out[12:18], out[18:24], out[6:12], zero, zero)


@dataclass
class _Layer:
    """The faces (one per sector) of one common-mode layer: rows with min(u) = ``common_kpa``,
    their residuals reaching ``upper_kpa``."""

    common_kpa: float
    upper_kpa: float
    faces: list


class PoseMap:
    """The smooth pressure-to-pose map of a sweep's samples, with its sensitivities (module docstring).

    Parameters
    ----------
    samples : dict
        ``pressure_kpa`` (M, N), ``tip_position_mm`` (M, 3), ``tip_axis`` (M, 3), optionally
        ``converged`` (M,) and ``dpos_du``, ``daxis_du`` (M, 3, N) (needed for ``"hermite"``,
        ``"linear"`` and more than one layer).
    kernel : str
        Kernel of the ``"rbf"`` faces (``scipy.interpolate.RBFInterpolator``).
    method : {"hermite", "linear", "rbf"}

    Attributes
    ----------
    n_chambers : int
    upper_kpa : float
        Largest sampled pressure.
    ok : (M,) bool
        The rows used (converged, finite).
    info : dict
        Samples per sector, the layers' common pressures, whether sensitivities were used,
        the face methods.
    """

    def __init__(self, samples: dict, kernel: str = "cubic", method: str = "hermite") -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        u = np.asarray(samples["pressure_kpa"], dtype=float)
        if u.ndim != 2 or u.shape[1] < 2:
            raise ValueError(f"pressure_kpa must have shape (M, N) with N >= 2, got {u.shape}")
        ok = np.asarray(samples.get("converged", np.ones(len(u), bool)), dtype=bool).copy()
        ok &= np.all(np.isfinite(u), axis=1)
        ok &= np.all(np.isfinite(samples["tip_position_mm"]), axis=1)
        ok &= np.all(np.isfinite(samples["tip_axis"]), axis=1)
        self.n_chambers = u.shape[1]
        self.ok = ok
        self.upper_kpa = float(u[ok].max()) if ok.any() else 0.0
        if not self.upper_kpa > 0:
            raise ValueError("the sweep has no converged sample with a non-zero pressure")
        pose, sens, has_sens = _node_data(samples, ok)
        self.method = method if has_sens else "rbf"
        low = u.min(axis=1) if self.n_chambers >= 3 else np.zeros(len(u))
        self._layers: list[_Layer] = []
        for c in np.unique(np.round(low[ok], 6)):
            rows = ok & (np.abs(low - c) <= LAYER_TOL_KPA)
            r = u[rows] - (c if c > 0 else 0.0)
            faces = [self._face(r, pose[rows], sens[rows], k, kernel) for k in range(self._n_sectors)]
            self._layers.append(_Layer(float(c), float(r.max()), faces))
        if len(self._layers) > 1 and not has_sens:
            raise ValueError("a sweep with common-mode layers needs its sensitivities (dpos_du, daxis_du)")
        faces0 = self._layers[0].faces
        self.info = {
            "samples_per_sector": [f.n_samples for f in faces0],
            "common_layers_kpa": [ly.common_kpa for ly in self._layers],
            "common_mode_sensitivities": has_sens,
            "upper_kpa": self.upper_kpa,
            "method": self.method,
            "face_methods": sorted({_face_method(f) for ly in self._layers for f in ly.faces}),
        }

    @property
    def _n_sectors(self) -> int:
        return self.n_chambers if self.n_chambers >= 3 else 1

    def _face(self, r: np.ndarray, pose: np.ndarray, sens: np.ndarray, k: int, kernel: str):
        """The interpolant of sector k's rows of one layer (residuals ``r`` (m, N))."""
        n = self.n_chambers
        k1 = (k + 1) % n
        others = [j for j in range(n) if j not in (k, k1)]
        rows = np.all(np.abs(r[:, others]) <= SAME_POINT_KPA, axis=1) if others else np.ones(len(r), bool)
        ab = r[rows][:, [k, k1]]
        _, first = np.unique(np.round(ab / SAME_POINT_KPA / 1e3), axis=0, return_index=True)
        first = np.sort(first)
        if first.size < 6:
            raise ValueError(
                f"sector {k} (chambers {k}, {k1}) has only {first.size} distinct converged samples; need >= 6"
            )
        ab, x, s = ab[first], pose[rows][first], sens[rows][first]  # s: (m, 12, N)
        g = s.sum(axis=2)
        if self.method != "rbf":
            face = _grid_face(ab, np.hstack([x, g]), s[:, :, k], s[:, :, k1], self.method)
            if face is not None:
                return face
            log.warning("sector %d: samples are no complete tensor grid; using the RBF interpolant", k)
        from scipy.interpolate import RBFInterpolator

        outputs = np.hstack([x, g, s[:, :, k], s[:, :, k1]])
        return _RbfFace(RBFInterpolator(ab / self.upper_kpa, outputs, kernel=kernel), self.upper_kpa, int(first.size))

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) for chamber pressures ``p`` (N,) kPa."""
        out = self.evaluate(p)
        return out.position_mm, out.axis

    def evaluate(self, p: np.ndarray) -> InterpolatedPose:
        """Tip pose and its sensitivities wrt the chamber pressures ``p`` (N,) kPa."""
        u = np.asarray(p, dtype=float)
        if u.shape != (self.n_chambers,) or not np.all(np.isfinite(u)):
            raise ValueError(f"p must be a finite vector of {self.n_chambers} pressures, got {np.shape(p)}")
        m, k, a, b = split_common_mode(u)
        x, xa, xb, xm = self._common_mode(m, k, a, b)
        n = self.n_chambers
        d = np.zeros((6, n))
        d[:, k] += xa
        d[:, (k + 1) % n] += xb
        if n >= 3:  # u_j = m for the chambers outside the sector: d/du_j = d/dm - d/da - d/db
            others = [j for j in range(n) if j not in (k, (k + 1) % n)]
            j = others[int(np.argmin(u[others]))]
            d[:, j] += xm - xa - xb
        v = x[3:6]
        norm = float(np.linalg.norm(v))
        axis = v / norm
        daxis = (d[3:6] - np.outer(axis, axis @ d[3:6])) / norm
        return InterpolatedPose(x[0:3], axis, d[0:3], daxis)

    def _common_mode(self, m: float, k: int, a: float, b: float):
        """(x, dx/da, dx/db, dx/dm), each (6,) (axis unnormalised), at m 1 + a e_k + b e_k+1."""
        layers = self._layers
        f0 = layers[0].faces[k](a, b)
        if len(layers) == 1:
            return f0.x + m * f0.g, f0.xa + m * f0.ga, f0.xb + m * f0.gb, f0.g
        cs = [ly.common_kpa for ly in layers]
        j = max(0, int(np.searchsorted(cs, m, side="right")) - 1)
        v0 = f0 if j == 0 else layers[j].faces[k](a, b)
        if j + 1 < len(layers) and max(a, b) <= layers[j + 1].upper_kpa + LAYER_TOL_KPA:
            v1 = layers[j + 1].faces[k](a, b)
            h = cs[j + 1] - cs[j]
            bt, dbt = hermite.basis(np.array([(m - cs[j]) / h]))
            w, dw = bt[:, 0], dbt[:, 0]

            def mix(p0, q0, p1, q1, wt):
                return wt[0] * p0 + wt[2] * h * q0 + wt[1] * p1 + wt[3] * h * q1

            xm = mix(v0.x, v0.g, v1.x, v1.g, dw) / h
            return mix(v0.x, v0.g, v1.x, v1.g, w), mix(v0.xa, v0.ga, v1.xa, v1.ga, w), \
                mix(v0.xb, v0.gb, v1.xb, v1.gb, w), xm  # fmt: skip
        s = m - cs[j]
        if j == 0:
            return v0.x + s * v0.g, v0.xa + s * v0.ga, v0.xb + s * v0.gb, v0.g
        vm = layers[j - 1].faces[k](a, b)
        dc = cs[j] - cs[j - 1]
        half = 0.5 * s * s / dc
        return (
            v0.x + s * v0.g + half * (v0.g - vm.g),
            v0.xa + s * v0.ga + half * (v0.ga - vm.ga),
            v0.xb + s * v0.gb + half * (v0.gb - vm.gb),
            v0.g + s * (v0.g - vm.g) / dc,
        )


def _face_method(face) -> str:
    return "rbf" if isinstance(face, _RbfFace) else face.method


def _node_data(samples: dict, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """(pose (M, 6), sensitivities (M, 6, N), finite sensitivities on every used row)."""
    pos = np.asarray(samples["tip_position_mm"], dtype=float)
    axis = np.asarray(samples["tip_axis"], dtype=float)
    n = np.shape(samples["pressure_kpa"])[1]
    dpos, daxis = samples.get("dpos_du"), samples.get("daxis_du")
    has = dpos is not None and daxis is not None
    sens = np.zeros((len(pos), 6, n))
    if has:
        sens = np.concatenate([np.asarray(dpos, float), np.asarray(daxis, float)], axis=1)
        has = bool(np.all(np.isfinite(sens[ok])))
    if not has:
        log.warning("sweep has no finite sensitivities: the common mode min(u) is ignored")
        sens = np.zeros((len(pos), 6, n))
    return np.hstack([pos, axis]), sens, has


def _grid_face(ab: np.ndarray, f: np.ndarray, fa6: np.ndarray, fb6: np.ndarray, method: str) -> _GridFace | None:
    """The tensor-grid face of distinct samples ``ab`` (m, 2), or None if they are no complete grid.

    ``f`` (m, 12) = [pose, g]; ``fa6``, ``fb6`` (m, 6) the exact pose slopes; the slopes of
    ``g`` and every twist come from finite differences on the grid."""
    key = np.round(ab / SAME_POINT_KPA / 1e3).astype(np.int64)
    ia, ai = np.unique(key[:, 0], return_inverse=True)
    ib, bi = np.unique(key[:, 1], return_inverse=True)
    na, nb = ia.size, ib.size
    if na < 2 or nb < 2 or na * nb != len(ab):
        return None
    idx = np.full((na, nb), -1)
    idx[ai.ravel(), bi.ravel()] = np.arange(len(ab))
    if np.any(idx < 0):
        return None
    a = np.array([ab[idx[i, 0], 0] for i in range(na)])
    b = np.array([ab[idx[0, j], 1] for j in range(nb)])
    F = f[idx]
    fa = np.concatenate([fa6[idx], hermite.gradient(F[..., 6:], a, 0)], axis=2)
    fb = np.concatenate([fb6[idx], hermite.gradient(F[..., 6:], b, 1)], axis=2)
    return _GridFace(a, b, F, fa, fb, hermite.cross_derivative(a, b, fa, fb), method, len(ab))


def resample(samples: dict, points_per_axis: int) -> dict:
    """The table's interpolant of ``samples`` sampled on ``points_per_axis`` equal steps per
    swept chamber of every face (each sector of each common-mode layer, from 0 to the
    layer's largest residual); duplicate pressure vectors once.

    Returns
    -------
    dict
        ``pressure_kpa`` (K, N), ``tip_position_mm``, ``tip_axis`` (K, 3), ``dpos_du``,
        ``daxis_du`` (K, 3, N), ``converged`` (K,) True and ``derived`` (K,) True (no row is
        a FEM solve).
    """
    table = PoseMap(samples)
    n = table.n_chambers
    rows: dict[tuple, np.ndarray] = {}
    for layer in table._layers:
        lv = np.linspace(0.0, layer.upper_kpa, points_per_axis)
        for k in range(table._n_sectors):
            for a in lv:
                for b in lv:
                    u = np.full(n, layer.common_kpa if n >= 3 else 0.0)
                    u[k] += a
                    u[(k + 1) % n] += b
                    rows.setdefault(tuple(np.round(u, 9)), u)
    P = np.array([rows[key] for key in sorted(rows)])
    poses = [table.evaluate(p) for p in P]
    m = len(P)
    return {
        "pressure_kpa": P,
        "tip_position_mm": np.array([x.position_mm for x in poses]),
        "tip_axis": np.array([x.axis for x in poses]),
        "dpos_du": np.array([x.dpos_du for x in poses]),
        "daxis_du": np.array([x.daxis_du for x in poses]),
        "converged": np.ones(m, bool),
        "derived": np.ones(m, bool),
    }
