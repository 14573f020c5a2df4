"""The simulated robot against the cavity wall (``plant.contact``, softnav.plant.contact_plant).

The ci robot's plant (its config's 10 % stiffer body) solves its own FEM model at every new
pressure state, warm from the last. In free space (the ci sphere, 300 mm) it must give the
cold solve from rest of ``softnav solve`` at the same pressures (the warm path is only a
shortcut) and no wall force. Next to a wall that passes 3 mm from its side at rest (a
600 mm sphere, its centre 286 mm off the axis on the side chamber 1 bends towards), the
bent body presses on the wall: a positive wall force pushing it back into the cavity, the
deepest penetration within the issue's 0.05 mm, the tip held short of the free one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from softnav.config import Config, load_config
from softnav.plant.contact_plant import ContactPlant
from softnav.plant.fem_plant import FemPlant, plant_config
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages.solve import solve, wall_from_config

ROOT = Path(__file__).resolve().parents[2]
#: chamber 1 at u_max, reached in equal warm steps
PATH = [np.array([55.0 * k / 4, 0.0, 0.0]) for k in range(1, 5)]


def _config(cavity: dict | None = None) -> Config:
    d = load_config(ROOT / "configs" / "ci.yaml").model_dump()
    if cavity is not None:
        d["cavity"] = cavity
    d["plant"]["contact"] = True
    return Config.model_validate(d)


def _plant(cfg: Config) -> ContactPlant:
    pv = FemPlant(pcc_sweep_data(n_per_axis=3).samples)  # the P-V curve only (not used here)
    return ContactPlant.from_config(plant_config(cfg), wall_from_config(cfg), pv)


@pytest.mark.slow  # two FEM models of the ci robot, 5 warm solves each (~6 s)
def test_the_plant_in_free_space_is_the_cold_solve_and_feels_no_wall():
    cfg = _config()
    plant = _plant(cfg)
    for u in PATH:
        x, n = plant.tip_pose(u)
    cold = solve(plant_config(cfg), PATH[-1], with_sensitivity=False).result
    assert cold.converged
    assert np.linalg.norm(x - cold.pose.position_mm) < 1e-3
    assert np.linalg.norm(n - cold.pose.axis) < 1e-5
    assert np.all(plant.contact_force_n() == 0.0)
    assert plant.contact_state.min_gap_mm > 50.0  # the body 55-56 mm from the wall


@pytest.mark.slow  # the ci robot's FEM with contact, 5 warm solves (~5 s)
def test_the_bent_plant_presses_on_a_wall_it_would_cross():
    cfg = _config({"shape": "sphere", "diameter_mm": 600.0, "center_mm": [286.0, 0.0, 30.0]})
    plant = _plant(cfg)
    forces = []
    for u in PATH:
        x, _ = plant.tip_pose(u)
        forces.append(plant.contact_force_n())
    free = solve(plant_config(cfg), PATH[-1], with_sensitivity=False).result.pose.position_mm
    # the free body's tip-face edge would cross the wall: its centre alone is 18 mm off the axis
    assert free[0] < -14.0
    f = forces[-1]
    assert np.linalg.norm(f) > 0.0
    assert f[0] > 0.9 * np.linalg.norm(f)  # the wall pushes back towards +x, into the cavity
    assert plant.contact_state.min_gap_mm >= -0.05
    assert x[0] > free[0] + 1.0  # the tip held short of the free one
    # the wall force grows as the chamber pushes harder
    norms = [float(np.linalg.norm(v)) for v in forces]
    assert norms[-1] > norms[-2] > 0.0
    assert plant.stats()["failures"] == 0


def test_a_payload_weighs_on_the_tip_along_the_plants_gravity():
    from softnav.plant.loads import tip_force_n

    d = load_config(ROOT / "configs" / "ci.yaml").model_dump()
    d["plant"]["tip_load"] = {"force_n": [0.01, 0.0, 0.0], "mass_g": 5.0}
    f = tip_force_n(Config.model_validate(d))
    assert np.allclose(f, [0.01, 0.0, -5e-3 * 9.81])  # ci: gravity along -z, 9.81 m/s^2


@pytest.mark.parametrize(
    ("plant", "key"), [({"model": "rom"}, "model"), ({"robot": None, "deviations": {}}, "deviations")]
)
def test_the_contact_plant_refuses_what_it_does_not_model(plant, key):
    from pydantic import ValidationError

    d = load_config(ROOT / "configs" / "ci.yaml").model_dump()
    d["plant"].update(contact=True, **plant)
    if key == "deviations":
        d["plant"]["robot"] = d["robot"]
        d["plant"].pop("shear_modulus_scale")
    with pytest.raises(ValidationError, match=f"contact: true.*{key}|{key}.*contact"):
        Config.model_validate(d)


@pytest.mark.slow  # the ci plant against the wall (6 warm solves) and one free solve (~8 s)
def test_the_qp_force_row_predicts_the_walls_push_conservatively():
    """The force limit's row (softnav.control.load_estimate.wall_force_row) from the free
    model's tip sensitivities and compliance at u0 against the plant's FEM with the wall:
    the push's growth per kPa of the chamber pressing the body on the wall. Measured at
    u0 = (30, 0, 0) kPa: 5.0 mN/kPa in the FEM, 6.0 predicted (the wall holds the body's
    side below the tip face, not the tip: the row overestimates, so the limit errs safe)."""
    from softnav.control.load_estimate import WallLimit, wall_force_row

    cfg = _config({"shape": "sphere", "diameter_mm": 600.0, "center_mm": [286.0, 0.0, 30.0]})
    plant = _plant(cfg)
    u0 = np.array([30.0, 0.0, 0.0])
    for k in range(1, 6):
        x, _ = plant.tip_pose(u0 * k / 5)
    f0 = plant.contact_force_n()
    nu = -(x - np.array([286.0, 0.0, 30.0]))
    nu /= np.linalg.norm(nu)  # the wall's inward normal at its point nearest the tip
    plant.tip_pose(u0 + np.array([1.0, 0.0, 0.0]))
    measured = float((plant.contact_force_n() - f0) @ nu)
    free = solve(plant_config(cfg), u0, tip_force_n=[0.0, 0.0, 0.0]).result
    a, _ = wall_force_row(free.dpos_du, free.dpos_df, WallLimit(nu, 0.0, 1.0))
    assert f0 @ nu > 0.05 and measured > 0.0
    assert measured <= a[0] <= 1.3 * measured
