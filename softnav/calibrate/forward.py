"""FEM forward solves of the probe points and their exact parameter sensitivities.

For each probe point i (measured pressures p_i) the model is solved at the current
physical parameters, warm-started from the point's own converged state at the previous
evaluation moved by the parameter predictor dU/dP (P - P_prev) (the point's tangent from
its last sensitivity solve; Newton at the same load from a nearby equilibrium: 2-4
iterations instead of the ~25 of a ramp from rest; from rest only when that fails;
measured on the ci probe, 20 points over four evaluations of a fit: 69-76 Newton
iterations per evaluation with the predictor, 86-93 without). At the converged state u*

    R(u*, theta) = 0  =>  K dU/dtheta_j = -dR/dtheta_j,

with K the converged tangent (the one of ``Newton.sensitivity``) and dR/dtheta_j assembled
analytically, using that the residual is linear in every FEM parameter at fixed u:

* law constant c_j (C10, C01, C20, C30: psi is linear in each): dR/dc_j = the solid's
  residual with c = e_j and K = 0;
* bulk modulus: the solid's residual with c = 0 and K = 1 (r_vol = K (v/V - 1) g);
* fibre modulus E_f: the wrap's fibre residual with EV = V (N = EV s(e) is linear in E);
* chamber gain g_k and pressure offset b_k (chamber k loaded by g_k (p_k - b_k)):
  dR/dg_k = -(p_k - b_k) f_k, dR/db_k = g_k f_k (f_k the unit follower load of chamber k);
* chamber geometry theta (core-pin radius, wall, centre radius or angle of one chamber):
  the semi-analytic shape derivative (Barthelemy & Haftka 1990, AIAA J. 28; the standard
  of structural shape optimisation): the mesh builder maps theta to the reference node
  positions X(theta) with the same topology, and dR/dtheta at fixed u is the central
  difference of the full residual of the models built at theta +- h (h = 1e-5 mm or deg:
  every element, fibre, follower face and the gravity load move with X, and nothing is
  missed); no whole solve is differenced. The tip pose also depends on theta directly (the
  tip nodes' X), a second central difference at fixed u. Cost per point and parameter:
  two residual assemblies without tangent, against a full warm-started solve each for
  finite differences of whole solves. The step is small because the residual at fixed u
  is sharply nonlinear in a chamber's radius: its ring fibres sit near the slack switch
  (measured on the ci robot at [40, 10, 25] kPa, chamber 2: h = 1e-2 mm gave the wrong
  sign, 1e-4 agrees with central differences of whole solves to 1e-5).

The pose derivative along dU/dtheta_j is the central difference of the Kabsch fit along
the linearised displacement, exactly as ``softnav.fem.solve.Newton.sensitivity`` does it
for pressures (step 1e-3 of the scaled coordinate: the fit is cheap and smooth, its
truncation error ~1e-6 relative). The registration part is analytic
(:mod:`softnav.calibrate.rigid`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from typing import overload

import numpy as np

from softnav.calibrate import rigid
from softnav.calibrate.params import fem_size, geometry_start, geometry_vector, geometry_with
from softnav.config import Config
from softnav.errors import ConfigError
from softnav.fem import compiled, solid
from softnav.fem.model import Model
from softnav.fem.solve import Newton, tip_pose
from softnav.mesh.build import build_mesh

log = logging.getLogger(__name__)

__all__ = ["Forward", "ParallelForward", "Prediction", "SensitivePrediction"]

#: step of the Kabsch fit's central difference (in the scaled coordinate x)
POSE_STEP = 1e-3


@dataclass
class Prediction:
    """Tracker-frame predictions of M points: ``position_mm`` (M, 3), ``axis`` (M, 3),
    the robot-frame tip centre ``centre_mm`` and ``axis_base`` (M, 3), ``converged`` (M,)."""

    position_mm: np.ndarray
    axis: np.ndarray
    centre_mm: np.ndarray
    axis_base: np.ndarray
    converged: np.ndarray
    backbone_mm: np.ndarray | None = None  # (M, L, 3) robot frame, the deformed centre line


@dataclass(kw_only=True)
class SensitivePrediction(Prediction):
    """A :class:`Prediction` with its derivatives ``dpos`` (M, 3, nx) and ``daxis``
    (M, 3, nx) w.r.t. x (what :meth:`Forward.evaluate` returns when given ``dPdx``)."""

    dpos: np.ndarray
    daxis: np.ndarray


def backbone(model: Model) -> np.ndarray:
    """(L, 3) the deformed body's centre line: the mean deformed position of the nodes of
    each reference height z (the mesh's node layers), base to tip."""
    X = model.mesh.points
    z = np.round(X[:, 2], 6)
    levels, inv = np.unique(z, return_inverse=True)
    x = X + model.u
    out = np.zeros((len(levels), 3))
    for k in range(3):
        out[:, k] = np.bincount(inv, x[:, k], len(levels)) / np.bincount(inv, None, len(levels))
    return out


#: step (mm or deg) of the shape derivative's central difference
SHAPE_STEP = 1e-5


def set_fem_parameters(model: Model, P: np.ndarray) -> None:
    """Write the FEM part of the physical vector into ``model`` (law constants, K, E_f, gains)."""
    n = model.mesh.n_chambers
    model.law = solid.Law(model.law.id, np.ascontiguousarray(P[0:4], dtype=np.float64))
    model.mu = model.law.initial_shear_modulus
    model.bulk = float(P[4])
    model.fibre_EV = float(P[5]) * model.fibre_V
    model.chamber_gain = np.asarray(P[6 : 6 + n], float).copy()
    model.chamber_offset_kpa = np.asarray(P[6 + n : 6 + 2 * n], float).copy()


def residual_derivatives(model: Model, p_kpa: np.ndarray, loads: list, which: np.ndarray) -> np.ndarray:
    """dR/dP_j (ndof, len(which)) at the model's current u, for the FEM entries ``which``
    of P (module docstring); zero on the clamped dofs."""
    n = model.mesh.n_chambers
    out = np.zeros((model.ndof, len(which)))
    v, g = np.zeros_like(model._v), np.zeros_like(model._g)
    for col, j in enumerate(which):
        r = out[:, col]
        if j < 5:  # a law constant (j < 4) or the bulk modulus (j == 4)
            c = np.zeros(4)
            bulk = 1.0 if j == 4 else 0.0
            if j < 4:
                c[j] = 1.0
            law = solid.Law(model.law.id, c)
            solid.assemble_residual(model.conn, model.dNdX, model.dV, model.u, law, bulk, r, v, g, model.basis)
        elif j == 5:  # fibre modulus
            x = model.mesh.points + model.u
            compiled.assemble_fibres(
                x, model.fibre_conn, model.fibre_B, model.fibre_V, model._pos_fibre, r, np.zeros(0), False
            )
        elif j < 6 + n:  # gain of chamber k: -(p_k - b_k) f_k (loads hold g_k f_k)
            k = j - 6
            gk = float(model.chamber_gain[k])
            r -= ((float(p_kpa[k]) - float(model.chamber_offset_kpa[k])) * 1e-3 / gk) * loads[k]
        else:  # offset of chamber k (kPa): +g_k f_k 1e-3
            r += 1e-3 * loads[j - 6 - n]
    out[model._fixed] = 0.0
    assert n == len(loads)
    return out


def predict_registered(c, a, Preg):
    """Tracker-frame tip position and axis from the robot-frame tip centre c and axis a
    (..., 3) and the registration (w (3) rad, t (3) mm, d coil offset mm)."""
    R = rigid.rotation(Preg[0:3])
    pos = (c + Preg[6] * a) @ R.T + Preg[3:6]
    return pos, a @ R.T


class Forward:
    """The FEM model of ``cfg.robot`` solved at M probe pressures, warm-started per point.

    ``pressure_kpa`` (M, N): the pressures the model is driven with (the measured ones).
    """

    def __init__(self, cfg: Config, pressure_kpa: np.ndarray):
        self.cfg = cfg
        self.model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
        self.geometry = geometry_vector(cfg.robot.geometry)  # (N, 4) of self.model
        self.p = np.asarray(pressure_kpa, float)
        self.states: list = [None] * len(self.p)
        # per point: (FEM entries j, P[j] at its state, dU/dP[j] there) for the predictor
        self._tangents: list = [None] * len(self.p)
        self._P = np.zeros(0)
        self.newton = Newton(self.model)
        self.linear = self.newton.linear
        self.solves = 0
        self.newton_iterations = 0

    # ------------------------------------------------------------------ geometry
    def _robot(self, G: np.ndarray):
        return self.cfg.robot.model_copy(update={"geometry": geometry_with(self.cfg.robot.geometry, G)})

    def _build(self, G: np.ndarray) -> Model:
        robot = self._robot(G)
        return Model.build(build_mesh(robot), robot, self.cfg.solver)

    def _set_geometry(self, G: np.ndarray) -> None:
        """Rebuild the model at the chamber geometry G (N, 4); the mesh keeps its topology,
        so every point's last equilibrium stays a warm start (of the new reference)."""
        if np.array_equal(G, self.geometry):
            return
        model = self._build(G)
        if model.u.shape != self.model.u.shape or not np.array_equal(model.conn, self.model.conn):
            raise ConfigError("calibrate.geometry: the mesh changed topology with the chamber geometry")
        self.model, self.geometry = model, np.array(G, float)
        self._tangents = [None] * len(self.p)  # of the old reference
        self.newton = Newton(self.model)
        self.linear = self.newton.linear

    def _shape_models(self, P: np.ndarray, which_geo: np.ndarray) -> list:
        """For each geometry entry j of P in ``which_geo``: the models at theta_j +- h."""
        gs = geometry_start(self.model.mesh.n_chambers)
        out = []
        for j in which_geo:
            pair = []
            for sign in (1.0, -1.0):
                G = self.geometry.copy().ravel()
                G[j - gs] += sign * SHAPE_STEP
                m = self._build(G.reshape(self.geometry.shape))
                set_fem_parameters(m, P)
                pair.append(m)
            out.append(pair)
        return out

    def _shape_derivatives(self, i: int, models: list):
        """dR/dtheta (ndof, G) and the direct d(centre)/dtheta, d(axis)/dtheta (3, G) of
        point i at its converged state (module docstring)."""
        m = self.model
        ck = m.checkpoint()
        p = self.p[i] * 1e-3
        dR = np.zeros((m.ndof, len(models)))
        dc, da = np.zeros((3, len(models))), np.zeros((3, len(models)))
        for col, (mp, mm) in enumerate(models):
            mp.restore(ck)
            mm.restore(ck)
            rp, _, _ = mp.residual(p, 1.0, tangent=False)
            rm, _, _ = mm.residual(p, 1.0, tangent=False)
            dR[:, col] = (rp - rm) / (2 * SHAPE_STEP)
            tp, tm = tip_pose(mp), tip_pose(mm)
            dc[:, col] = (tp.position_mm - tm.position_mm) / (2 * SHAPE_STEP)
            da[:, col] = (tp.axis - tm.axis) / (2 * SHAPE_STEP)
        dR[m._fixed] = 0.0
        return dR, dc, da

    # ------------------------------------------------------------------ one point
    def _newton_from(self, state, p_kpa) -> Newton:
        """The one Newton solver (one sparse factorisation object: creating a pardiso
        solver costs ~0.2-0.9 s, measured) set to start at ``state`` (None: rest) loaded
        by ``p_kpa``."""
        m, newton = self.model, self.newton
        if state is None:
            m.set_displacement(np.zeros_like(m.u))
            newton.p_kpa, newton.gscale = np.zeros(m.mesh.n_chambers), 0.0
        else:
            m.restore(state)
            newton.p_kpa, newton.gscale = np.asarray(p_kpa, float).copy(), 1.0
        return newton

    def _predicted(self, i: int) -> Newton:
        """The Newton solver set to start at point i's last equilibrium moved by the
        parameter predictor dU/dP (P - P_state) (the tangent the point's last sensitivity
        solve left, :meth:`_sensitivity`), where one is held."""
        newton = self._newton_from(self.states[i], self.p[i])
        t = self._tangents[i]
        if t is not None:
            which, P0, dU = t
            dP = self._P[which] - P0
            if np.any(dP):
                m = self.model
                m.set_displacement(m.u + (dU @ dP).reshape(m.u.shape))
        return newton

    def _solve_point(self, i: int) -> bool:
        res = None
        if self.states[i] is not None:  # Newton at the new parameters from the last equilibrium
            res = self._predicted(i).solve(self.p[i], increments=1)
            if not res.converged:
                res = self._newton_from(self.states[i], self.p[i]).solve(self.p[i], increments=4)
        else:
            res = self._continue_from_nearest(i)
        if res is None or not res.converged:
            res = self._newton_from(None, None).solve(self.p[i])
        self.solves += 1
        self.newton_iterations += res.newton_iterations
        if res.converged:
            self.states[i] = self.model.checkpoint()
        return bool(res.converged)

    def _continue_from_nearest(self, i: int):
        """A first solve of point i: continuation from the solved point j nearest in
        pressure with the tangent predictor u_j + dU/dp (p_i - p_j) (K dU/dp_k = f_k at
        u_j, as the sweep's continuation), then Newton at the full load; if that fails, a
        load ramp from u_j. None if no point is solved yet."""
        done = [j for j, s in enumerate(self.states) if s is not None]
        if not done:
            return None
        j = min(done, key=lambda k: float(np.linalg.norm(self.p[k] - self.p[i])))
        m = self.model
        newton = self._newton_from(self.states[j], self.p[j])
        _, K, loads = m.residual(self.p[j] * 1e-3, 1.0)
        F = np.column_stack(loads)
        F[m._fixed] = 0.0
        self.linear.factorize(K)
        m.advance(self.linear.solve(F @ ((self.p[i] - self.p[j]) * 1e-3)))
        newton.p_kpa = self.p[i].copy()
        res = newton.solve(self.p[i], increments=1)
        if res.converged:
            return res
        return self._newton_from(self.states[j], self.p[j]).solve(self.p[i])

    def _sensitivity(self, i: int, which: np.ndarray, dPdx_fem: np.ndarray, shape_models=None):
        """d(centre)/dx and d(axis)/dx (3, nx) of point i at its converged state, through
        dU/dx = sum_j dU/dP_j dP_j/dx (the geometry entries of ``which`` by the shape
        derivative, with ``shape_models`` from :meth:`_shape_models`)."""
        m = self.model
        gs = geometry_start(m.mesh.n_chambers)
        fem, geo = which[which < gs], which[which >= gs]
        _, K, loads = m.residual(self.p[i] * 1e-3, 1.0)
        dRP = residual_derivatives(m, self.p[i], loads, fem)  # (ndof, len(fem))
        nx = dPdx_fem.shape[1]
        dc, da = np.zeros((3, nx)), np.zeros((3, nx))
        if len(geo):
            dRg, dcg, dag = self._shape_derivatives(i, shape_models)
            dRP = np.hstack([dRP, dRg])
            dc += dcg @ dPdx_fem[geo]
            da += dag @ dPdx_fem[geo]
        self.linear.factorize(K)
        dUP = -self.linear.solve(dRP).reshape(m.ndof, -1)  # dU/dP of the FEM entries
        self._tangents[i] = (which, self._P[which].copy(), dUP)
        dU = dUP @ dPdx_fem[which]  # (ndof, nx)
        for k in range(nx):
            du = dU[:, k].reshape(-1, 3)
            if not np.any(du):
                continue
            pp = tip_pose(m, m.u + POSE_STEP * du)
            pm = tip_pose(m, m.u - POSE_STEP * du)
            dc[:, k] += (pp.position_mm - pm.position_mm) / (2 * POSE_STEP)
            da[:, k] += (pp.axis - pm.axis) / (2 * POSE_STEP)
        return dc, da

    # ------------------------------------------------------------------ all points
    @overload
    def evaluate(
        self, P: np.ndarray, dPdx: None = None, points=None, with_shapes: bool = False, progress=None
    ) -> Prediction: ...

    @overload
    def evaluate(
        self, P: np.ndarray, dPdx: np.ndarray, points=None, with_shapes: bool = False, progress=None
    ) -> SensitivePrediction: ...

    def evaluate(
        self, P: np.ndarray, dPdx: np.ndarray | None = None, points=None, with_shapes: bool = False, progress=None
    ) -> Prediction:
        """Solve the points ``points`` (default all) at the physical vector P; with
        ``dPdx`` (len(P), nx) also the derivatives of the predictions w.r.t. x (a
        :class:`SensitivePrediction`)."""
        n = self.model.mesh.n_chambers
        gs, nfem = geometry_start(n), fem_size(n)
        self._set_geometry(np.asarray(P[gs:nfem], float).reshape(n, 4))
        set_fem_parameters(self.model, P)
        self._P = np.asarray(P[:nfem], float).copy()
        idx = np.arange(len(self.p)) if points is None else np.asarray(points)
        M = len(idx)
        c, a, ok = np.full((M, 3), np.nan), np.full((M, 3), np.nan), np.zeros(M, bool)
        nx = 0 if dPdx is None else dPdx.shape[1]
        dc, da = np.zeros((M, 3, nx)), np.zeros((M, 3, nx))
        which = np.array([], int)
        if dPdx is not None:
            which = np.flatnonzero(np.any(dPdx[:nfem] != 0, axis=1))
        shape_models = self._shape_models(P, which[which >= gs]) if len(which) else []
        shapes: list = []
        for row, i in enumerate(idx):
            ok[row] = self._solve_point(int(i))
            if progress is not None and (row + 1) % 10 == 0:
                progress(f"calibrate: {row + 1}/{M} points solved")
            if with_shapes:
                shapes.append(backbone(self.model) if ok[row] else None)
            if not ok[row]:
                continue
            pose = tip_pose(self.model)
            c[row], a[row] = pose.position_mm, pose.axis
            if dPdx is not None and len(which):
                dc[row], da[row] = self._sensitivity(int(i), which, dPdx[:nfem], shape_models)
        pos, ax = predict_registered(c, a, P[nfem:])
        if dPdx is None:
            pred = Prediction(pos, ax, c, a, ok)
        else:
            dpos, daxis = self._chain_registration(P[nfem:], c, a, dc, da, dPdx[nfem:])
            pred = SensitivePrediction(pos, ax, c, a, ok, dpos=dpos, daxis=daxis)
        if with_shapes and shapes:
            L = max(len(b) for b in shapes if b is not None)
            pred.backbone_mm = np.stack([b if b is not None else np.full((L, 3), np.nan) for b in shapes])
        return pred

    @staticmethod
    def _chain_registration(Preg, c, a, dc, da, dPdx_reg):
        """Tracker-frame derivatives (M, 3, nx): the FEM part rotated (coil offset
        included), plus the registration's own analytic columns."""
        w, d = Preg[0:3], float(Preg[6])
        R = rigid.rotation(w)
        dpos = np.einsum("ij,mjx->mix", R, dc + d * da)
        dax = np.einsum("ij,mjx->mix", R, da)
        for m in range(len(c)):
            if not np.all(np.isfinite(c[m])):
                continue
            v = c[m] + d * a[m]
            Jw_p, Jw_a = rigid.d_rotate(w, v), rigid.d_rotate(w, a[m])
            # d/dP_reg: w (3), t (3), d (1)
            Dp = np.hstack([Jw_p, np.eye(3), (R @ a[m])[:, None]])
            Da = np.hstack([Jw_a, np.zeros((3, 3)), np.zeros((3, 1))])
            dpos[m] += Dp @ dPdx_reg
            dax[m] += Da @ dPdx_reg
        return dpos, dax


#: processes of :class:`ParallelForward`: fixed, not the machine's core count, so that the
#: calibration is the same bit for bit everywhere (a point's first solve continues from
#: the nearest point its own process has solved, so the split of the points is part of
#: the result)
WORKERS = 2


def _forward_process(conn, config_json: str, pressure_kpa: np.ndarray) -> None:
    """A :class:`ParallelForward` process: a :class:`Forward` of all points that solves
    the ones it is sent, keeping their equilibria and tangents between evaluations."""
    fwd = Forward(Config.model_validate_json(config_json), pressure_kpa)
    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        P, dPdx, points, with_shapes = msg
        try:
            conn.send(("ok", fwd.evaluate(P, dPdx, points, with_shapes=with_shapes)))
        except Exception as e:  # sent to the parent, which raises it
            conn.send(("error", e))


class ParallelForward:
    """:class:`Forward` over :data:`WORKERS` processes: process k owns the points i with
    i % WORKERS == k (so each point's warm start stays in its process), and
    :meth:`evaluate` solves both halves at once and joins them in the order asked for.
    On the ci probe (80 points, 20-node mesh) one evaluation takes half the serial time.
    Use as a context manager (the processes stop at exit)."""

    def __init__(self, cfg: Config, pressure_kpa: np.ndarray, timeout_s: float = 120.0):
        from softnav.sweep.executors import start_solver_process

        self.p = np.asarray(pressure_kpa, float)
        self._procs = []
        try:
            for k in range(WORKERS):
                proc, conn, _ = start_solver_process(
                    _forward_process,
                    (cfg.model_dump_json(), self.p),
                    f"softnav-calibrate-{k}",
                    "the calibration's solver process",
                    timeout_s,
                )
                self._procs.append((proc, conn))
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> "ParallelForward":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the processes."""
        from softnav.sweep.executors import stop_solver_process

        for proc, conn in self._procs:
            stop_solver_process(proc, conn)
        self._procs = []

    def evaluate(self, P, dPdx=None, points=None, with_shapes: bool = False, progress=None):
        """:meth:`Forward.evaluate` (``progress`` is called once, when all are solved)."""
        idx = np.arange(len(self.p)) if points is None else np.asarray(points, int)
        parts = [np.flatnonzero(idx % WORKERS == k) for k in range(WORKERS)]
        for (_, conn), rows in zip(self._procs, parts, strict=True):
            conn.send((P, dPdx, idx[rows], with_shapes))
        results = []
        for proc, conn in self._procs:
            try:
                status, value = conn.recv()
            except EOFError:
                raise RuntimeError(f"the calibration's solver process exited (exit code {proc.exitcode})") from None
            if status == "error":
                raise value
            results.append(value)
        if progress is not None:
            progress(f"calibrate: {len(idx)}/{len(idx)} points solved")
        return _join(results, parts, len(idx))


def _join(results: list, parts: list, M: int):
    """One prediction of M rows from the workers' predictions of rows ``parts``."""
    first = results[0]
    out: dict[str, np.ndarray | None] = {}
    for f in dataclass_fields(first):
        vals = [getattr(r, f.name) for r in results]
        if any(v is None for v in vals):
            if f.name == "backbone_mm" and any(v is not None for v in vals):
                vals = [v for v in vals if v is not None]
            else:
                out[f.name] = None
                continue
        if f.name == "backbone_mm":
            L = max(v.shape[1] for v in vals)
            full = np.full((M, L, 3), np.nan)
            for v, rows in zip([getattr(r, f.name) for r in results], parts, strict=True):
                if v is not None:
                    full[rows, : v.shape[1]] = v
            out[f.name] = full
            continue
        v0 = vals[0]
        full = np.zeros((M, *v0.shape[1:]), v0.dtype)
        for v, rows in zip(vals, parts, strict=True):
            full[rows] = v
        out[f.name] = full
    return type(first)(**out)
