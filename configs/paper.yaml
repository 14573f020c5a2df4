# The paper's robot and experiment (Lee et al., "FEM-based Soft Robotic Control Framework
# for Intracavitary Navigation"). Values the paper does not give are chosen and justified
# in docs/model.md.
name: paper
robot:
  geometry:
    n_chambers: 3
    chamber_inner_radius_mm: 2.0     # paper: 4 mm internal diameter
    chamber_outer_radius_mm: 4.0     # paper: 8 mm outer diameter
    pitch_radius_mm: 5.5             # chosen: 1.5 mm web to the axis, 1.5 mm between chambers
    outer_radius_mm: 11.0            # chosen: 1.5 mm secondary moulding skin
    length_mm: 120.0                 # chosen: 115 deg bending at u_max, upright (docs/model.md)
    tip_cap_mm: 6.0
  divisions:
    chamber_segments: 8
    wall_layers: 1
    web_layers: 1
    core_layers: 1
    axial_layers: 17
    cap_layers: 4
  material:
    shear_modulus_mpa: 0.038         # Ecoflex 00-50, Yeoh C10 = 0.019 MPa (Elsayed et al. 2014) -> mu = 2 C10
    bulk_modulus_mpa: 19.0           # K/mu = 500 (nu = 0.499): nearly incompressible
    density_kg_m3: 1070.0
  wrapping:
    fibre_modulus_mpa: 70000.0       # Kevlar 29
    fibre_diameter_mm: 0.25
    wrap_pitch_mm: 1.0
  u_max_kpa: 55.0                  # chosen: 115 deg upright; no limit point near it (docs/model.md)
solver:
  # gravity in the robot frame (base at z = 0, axis +z): [0, 0, -1] = the robot points up.
  # Hanging ([0, 0, 1]) halves the bending at u_max (docs/model.md, Geometry)
  gravity_direction: [0.0, 0.0, -1.0]
  gravity_m_s2: 9.81
sweep:
  # 13 levels per chamber, graded towards 0 kPa, where an unpressurised chamber's wrap goes
  # from slack to taut; the lookup samples the sweep's Hermite interpolant. 91 points
  # (the 31 x 31 grid: 496) solved in 309 s on 2 workers, table error max 0.010 mm /
  # 0.004 deg at the 12 held-out points (docs/sweep.md "The table and its error")
  levels_kpa: [0.0, 1.0, 2.5, 4.5, 7.0, 10.0, 14.0, 19.0, 25.0, 32.0, 40.0, 47.5, 55.0]
# The controller's table: the paper's 31 x 31 targets per face, sampled from the sweep's
# Hermite interpolant whatever grid the sweep solves (docs/sweep.md "The table and its error")
lookup:
  points_per_axis: 31
controller:
  # The exact FEM sensitivities (the sweep stores them) instead of the paper's Jacobian fitted
  # to the FOV neighbours (eq. 5), and gain 0.7 with the reference feedforward (default on).
  # Fake-clock replay on this pipeline's lookup and truth sweep (studies/replay.py, 4
  # plant seeds, pose filter 0.7; measured RMS / true RMS / true max, mm): fitted g 0.5
  # 1.32 / 1.07 / 3.4, g 0.7 2.28 / 2.10 / 12.0 (loses the path), g 1.0 4.61 / 4.54 / 19.7;
  # analytic g 0.5 1.14 / 0.85 / 2.6, g 0.7 1.06 / 0.73 / 2.5, g 1.0 1.04 / 0.69 / 2.3. The
  # fitted Jacobian on the 10 deg FOV is what leaves this loop little stability margin;
  # with the sensitivities it is stable to g = 1 at least, and 0.7 sits inside that range.
  jacobian: analytic
  gain: 0.7
track:
  # the pose filter helps the ci loop and rescues the fitted-Jacobian loop here (g 0.5: 2.34
  # -> 1.32 mm), but with the analytic Jacobian at g 0.7 it costs a little (replay, 4 seeds,
  # filter gain 1 / 0.85 / 0.7 / 0.5: true RMS 0.68 / 0.69 / 0.73 / 0.85 mm): off
  pose_filter: none
