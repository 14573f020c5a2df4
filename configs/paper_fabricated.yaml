# configs/paper.yaml (the controller's model, unchanged) driving a fabricated simulated robot
# (docs/probe.md "The fabricated robot"): its own Yeoh silicone, seeded per-chamber
# moulding deviations, a tilted mount, a mis-registered EM tracker, sensor errors and a
# compliant line. The model sections are paper.yaml's; only name and plant differ.
name: paper_fabricated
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
plant:
  # The simulated robot, in absolute terms: calibration changes robot:, never this.
  robot:
    geometry:
      n_chambers: 3
      chamber_inner_radius_mm: 2.0
      chamber_outer_radius_mm: 4.0
      pitch_radius_mm: 5.5
      outer_radius_mm: 11.0
      length_mm: 120.0
      tip_cap_mm: 6.0
    divisions:
      # finer than the model's 8 / 17 / 4, as a real robot is finer than any model of it
      # (docs/probe.md "The truth's mesh")
      chamber_segments: 8
      wall_layers: 1
      web_layers: 1
      core_layers: 1
      axial_layers: 26
      cap_layers: 6
    material:
      # Ecoflex 00-50 as Yeoh (Elsayed et al., Soft Robotics 1(4), 2014: C10 0.019, C20 9e-4,
      # C30 -4.75e-6 MPa; C20, C30 to re-check against the paper) from a batch 8 % stiffer in
      # C10 (cure and mixing: docs/probe.md)
      law: yeoh
      c10_mpa: 0.0205
      c20_mpa: 0.0009
      c30_mpa: -0.00000475
      bulk_modulus_mpa: 20.5         # K = 500 mu0, mu0 = 2 C10
      density_kg_m3: 1070.0
    wrapping:
      fibre_modulus_mpa: 70000.0
      fibre_diameter_mm: 0.25
      wrap_pitch_mm: 1.0
    u_max_kpa: 55.0
  deviations: {}                   # the documented defaults (softnav.config.RigDeviations)
  # the pump's pressure sensors' stated tolerance (|reading - true| over [0, u_max]): the
  # drawn sensor errors reach 1.10 kPa (chamber 1: gain 0.985, offset -0.29 kPa); pump and
  # host hold readings <= u_max - 1.5 kPa, so the true pressure stays <= u_max
  sensor_tolerance_kpa: 1.5
  # every sector solved (no symmetry copies) on a uniform grid of 5 levels, with the common-
  # mode layers below 177 points on the finer mesh, 2185 s on 2 cores; the truth table's
  # held-out error 0.12 mm RMS, 0.34 mm max (docs/probe.md "The truth grid's interpolation error")
  points_per_axis: 5
  # common-mode layers (every chamber pressurised; docs/probe.md "The truth sweep"): the
  # two-chamber grids alone reach such states by a first-order rule, measured on the ci
  # robot up to 4.5 mm / 8 deg off a direct FEM solve; with 5 levels 0.20 mm / 0.34 deg
  common_levels: 5
calibrate:
  # the lab's registration of the tracker to the robot base, measured before the probe
  # (the host takes the tracker frame as the base frame: identity) and its stated
  # uncertainty, 1 sd per axis; the fitted registration is a MAP estimate around it. The
  # rig's truth (plant.deviations: the tracker's registration error and the mount's tilt
  # and offset together) is 0.74 deg and 1.24 mm from it (docs/calibration.md)
  registration_prior:
    rotation_deg: [0.0, 0.0, 0.0]
    translation_mm: [0.0, 0.0, 0.0]
    rotation_sd_deg: 0.5
    translation_sd_mm: 1.0
  # the pump's sensors' zero errors, fitted with their stated uncertainty (1 sd) as the
  # prior: without them the fit puts them into the registration's tilt (docs/calibration.md)
  pressure_offsets: true
  pressure_offset_sd_kpa: 0.5
  # the moulding's chamber placement (0.15 mm sd at the 5.5 mm pitch radius: 1.56 deg per
  # chamber, 0.90 deg their mean): the chambers' common rotation about the axis is the
  # registration's rotation z to every tip pose, so it is marginalised there
  chamber_angle_sd_deg: 0.9
  # the model's discretisation error as a stiffness scale (1 sd): the model refitted to a
  # robot at twice its divisions found a shear modulus 7 % lower (docs/calibration.md)
  stiffness_model_sd: 0.07
probe:
  # the calibration run on the fake clock (the same firmware and protocol clients, no
  # waiting; docs/probe.md): reproducible bit for bit, so the calibrated model and its
  # tables are too; the closed loop (track) stays in real time
  realtime: false
