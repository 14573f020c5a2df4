"""Why the reduced model misses issue 12's 0.2 mm, measured: local bases against the global one.

    python benchmarks/rom_local_study.py --sweep SWEEP.h5 [--levels 6] [--points 10]
        [--neighbours 12,24,40] [--global-modes 48] [--mixed-fibres 6,20]

On the paper robot (configs/paper.yaml; SWEEP.h5 its sweep with displacements). Every
reduced solve here is *unreduced* (every element, weight 1: no ECSW), so what is measured
is the reduced space and the formulation, not the hyper-reduction.

1. Full FEM solves (continuation from the nearest snapshot) at the interior grid
   u_max {1..L}/L in every chamber (one per rotation orbit, rotated copies added), with
   their displacement sensitivities, and at ``--points`` random held-out pressures in
   [0, u_max]^3 (seed 12: bench_rom.py's points).
2. Per held-out point and per K in ``--neighbours``: the local affine basis of the K
   snapshots nearest in pressure (offset: the nearest; directions: the others minus it,
   plus every neighbour's dU/dp, each computed from its converged state), Galerkin
   Newton from the nearest snapshot. Printed: tip error against the FEM and the
   largest nodal error of the truth's projection on the same affine space; their ratio
   is the locking amplification.
3. The global POD basis (``--global-modes``) with the fibres in a mixed form: fibre forces
   N = Xi s from ``--mixed-fibres`` POD modes of the snapshots' fibre forces, condensed
   (Xi^T diag(L) (e(u) - N/EA) = 0), against the same basis with the full tension-only
   trusses.

The last line is a JSON object with the errors per variant.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.yaml")
    ap.add_argument("--sweep", type=Path, required=True, help="sweep.h5 of the config with displacements")
    ap.add_argument("--levels", type=int, default=6, help="interior grid levels per chamber")
    ap.add_argument("--points", type=int, default=10)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--neighbours", default="12,24,40")
    ap.add_argument("--global-modes", type=int, default=48)
    ap.add_argument("--mixed-fibres", default="6,20", help="fibre-force modes ('' to skip)")
    args = ap.parse_args()

    from bench_rom import paper_config  # type: ignore[import-not-found]

    from softnav.fem import kernels
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton, tip_pose
    from softnav.mesh.build import build_mesh
    from softnav.rom.basis import pod, rotation_maps
    from softnav.rom.build import SnapshotSet, interior_points, read_snapshots
    from softnav.rom.model import ReducedModel, ReducedNewton, RomSample

    cfg = paper_config(args.config)
    P, U = read_snapshots(args.sweep, cfg)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    N = model.mesh.n_chambers
    maps = rotation_maps(model.mesh.points, N)
    base = SnapshotSet(P, U, maps)

    def fem(p, snaps):
        i = snaps.nearest(p)
        model.set_displacement(snaps.field(i))
        nw = Newton(model)
        nw.p_kpa, nw.gscale = snaps.P[i].copy(), 1.0
        r = nw.solve(p, increments=4, with_sensitivity=True)
        assert r.converged, r.message
        return model.u.copy(), r.pose

    t = time.perf_counter()
    P_int = interior_points(cfg.robot.u_max_kpa, args.levels, N)
    U_int = np.array([fem(p, base)[0] for p in P_int])
    rng = np.random.default_rng(args.seed)
    P_test = rng.uniform(0.0, cfg.robot.u_max_kpa, size=(args.points, N))
    truth = [fem(p, base) for p in P_test]
    print(f"{len(P_int)} interior + {len(P_test)} held-out FEM solves: {time.perf_counter() - t:.0f} s")
    snaps = SnapshotSet(np.concatenate([P, P_int]), np.concatenate([U, U_int]), maps)

    sens_cache: dict[int, np.ndarray] = {}

    def sensitivity(i: int) -> np.ndarray:
        if i not in sens_cache:
            model.set_displacement(snaps.field(i))
            nw = Newton(model)
            nw.p_kpa, nw.gscale = snaps.P[i].copy(), 1.0
            nw.sensitivity()
            sens_cache[i] = nw.dU_dp.copy()
        return sens_cache[i]

    full = RomSample.full(model)
    out: dict = {"points": P_test.tolist(), "local": {}, "global": {}}
    for K in [int(k) for k in args.neighbours.split(",") if k]:
        errs, projs = [], []
        for p, (ut, pose) in zip(P_test, truth):
            idx = np.argsort(np.linalg.norm(snaps.P - p, axis=1))[:K]
            u0 = snaps.field(idx[0]).ravel()
            D = [snaps.field(j).ravel() - u0 for j in idx[1:]]
            D += [c * 10.0 for j in idx for c in sensitivity(int(j)).T]  # 10 kPa of each
            B = np.linalg.svd(np.array(D).T, full_matrices=False)[0]
            B[model._fixed] = 0.0
            B = np.linalg.qr(B)[0]
            rn = ReducedNewton(ReducedModel(model, B, full, offset=u0), cfg.solver)
            rn.p_kpa, rn.gscale = snaps.P[idx[0]].copy(), 1.0
            r = rn.solve(p, increments=2)
            e = float(np.linalg.norm(r.pose.position_mm - pose.position_mm)) if r.converged else math.inf
            d = ut.ravel() - u0
            projs.append(float(np.linalg.norm((d - B @ (B.T @ d)).reshape(-1, 3), axis=1).max()))
            errs.append(e)
        print(
            f"local basis, K = {K} (n = {B.shape[1]}): tip error max {max(errs):.3f} mm, median "
            f"{np.median(errs):.4f} mm; projection error median {np.median(projs):.5f} mm; "
            f"amplification (tip / projection) median {np.median(np.array(errs) / np.array(projs)):.0f}"
        )
        out["local"][K] = {"tip_error_mm": errs, "projection_error_mm": projs}

    # the global basis, tension-only trusses against fibre forces in a mixed form
    V, _ = pod(np.concatenate([U, U_int]), maps, args.global_modes)
    V[model._fixed] = 0.0
    lines, X = np.asarray(model.mesh.trusses), model.mesh.points
    Xl = X[lines]
    Lt = np.linalg.norm(Xl[:, 1] - Xl[:, 0], axis=1)
    EA = np.asarray(model.truss_EA, float)
    Vd = V.reshape(-1, 3, V.shape[1])[lines[:, 1]] - V.reshape(-1, 3, V.shape[1])[lines[:, 0]]
    F = np.stack([kernels.truss_axial_force(Xl + snaps.field(i)[lines], Xl, EA) for i in range(len(snaps.P))])
    Uf = np.linalg.svd(F.T, full_matrices=False)[0]
    no_truss = RomSample(full.hexes, full.hex_w, np.zeros(0, np.int64), np.zeros(0), full.faces, full.face_w)
    rom_solid = ReducedModel(model, V, no_truss)
    rom_std = ReducedModel(model, V, full)

    def solve(residual, q, p0, p):
        for lam in np.linspace(0, 1, 5)[1:]:
            pp = p0 + lam * (p - p0)
            for _ in range(60):
                R, Kr = residual(q, pp)
                dq = -np.linalg.solve(Kr, R)
                q = q + dq
                if np.linalg.norm(dq) < 1e-6 and np.linalg.norm(R) < 1e-6:
                    break
        return q

    for m_f in [0] + [int(m) for m in args.mixed_fibres.split(",") if m]:
        Xi = Uf[:, : max(m_f, 1)]
        Ainv = np.linalg.inv(Xi.T @ ((Lt / EA)[:, None] * Xi))

        def residual(q, p, Xi=Xi, Ainv=Ainv, m_f=m_f):
            if m_f == 0:
                R, Kr, _ = rom_std.residual(q, p)
                return R, Kr
            R, Kr, _ = rom_solid.residual(q, p)
            u = (V @ q).reshape(-1, 3)
            dx = Xl[:, 1] + u[lines[:, 1]] - Xl[:, 0] - u[lines[:, 0]]
            ln = np.linalg.norm(dx, axis=1)
            nv = dx / ln[:, None]
            Be = np.einsum("ti,tin->tn", nv, Vd) / Lt[:, None]
            G = Xi.T @ (Lt[:, None] * Be)
            Nf = Xi @ (Ainv @ (Xi.T @ (Lt * (ln / Lt - 1.0))))
            Pv = Vd - nv[:, :, None] * np.einsum("ti,tin->tn", nv, Vd)[:, None, :]
            Kg = np.einsum("t,tin,tim->nm", Nf / ln, Pv, Vd)
            return R + Be.T @ (Lt * Nf), Kr + G.T @ Ainv @ G + Kg

        errs = []
        for p, (_, pose) in zip(P_test, truth):
            i = snaps.nearest(p)
            q = solve(residual, V.T @ snaps.field(i).ravel(), snaps.P[i], p)
            model.set_displacement((V @ q).reshape(-1, 3))
            errs.append(float(np.linalg.norm(tip_pose(model).position_mm - pose.position_mm)))
        label = "tension-only trusses" if m_f == 0 else f"mixed fibre forces, {m_f} modes"
        print(
            f"global basis n = {args.global_modes}, {label}: tip error max {max(errs):.3f} mm, "
            f"median {np.median(errs):.3f}"
        )
        out["global"][m_f] = errs
    print(json.dumps(out))


if __name__ == "__main__":
    main()
