# configs/ci.yaml (the controller's model, unchanged) driving a fabricated simulated robot
# (docs/probe.md "The fabricated robot"): its own Yeoh silicone, seeded per-chamber
# moulding deviations, a tilted mount, a mis-registered EM tracker, sensor errors and a
# compliant line. The model sections are ci.yaml's; only name and plant differ.
name: ci_fabricated
robot:
  geometry:
    n_chambers: 3
    chamber_inner_radius_mm: 2.0
    chamber_outer_radius_mm: 4.0
    pitch_radius_mm: 5.5
    outer_radius_mm: 11.0
    length_mm: 60.0
    tip_cap_mm: 6.0
  divisions:
    chamber_segments: 8
    axial_layers: 8
    cap_layers: 2
  material:
    shear_modulus_mpa: 0.038
    bulk_modulus_mpa: 19.0
    density_kg_m3: 1070.0
  u_max_kpa: 55.0
solver:
  # gravity in the robot frame (base at z = 0, axis +z): [0, 0, -1] = the robot points up.
  # Hanging ([0, 0, 1]) halves the bending at u_max (docs/model.md, Geometry)
  gravity_direction: [0.0, 0.0, -1.0]
  gravity_m_s2: 9.81
sweep:
  points_per_axis: 5
  # the deformed body of every solved sample (25 x 785 nodes): Fig. 7 and `softnav view` draw the FEM shapes
  store_displacements: true
  # the model's common-mode layers, as the truth sweep's (plant.common_levels): the ci
  # figure-eight's open-loop commands reach min(u) = 9.5 kPa, where the two-chamber grids'
  # first-order rule was 1.98 mm RMS (pointing) off direct FEM solves of the calibrated
  # model, 0.58 mm with these layers (docs/calibration.md, "The open-loop floor")
  common_levels: 5
# The ci robot is shorter (L = 60 mm) and bends only ~35 deg at u_max (the 10 % stiffer
# plant ~31 deg), so the figure-eight is smaller than the paper's to stay reachable, and
# one 200-point loop at 50 Hz keeps the track run at a few seconds.
trajectory:
  size_deg: 20.0
  points_per_loop: 200
  loops: 1
track:
  rate_hz: 50.0
controller:
  # with the reference feedforward (controller.feedforward, default on) the gain only
  # corrects errors; fake-clock replay on the ci tables, 6 plant seeds, pose filter 0.7:
  # gain 0.7 measured RMS 1.38 mm (true 0.87), gain 1.0 1.37 (0.86); 0.7 keeps more of
  # the stability margin (docs/controller.md)
  gain: 0.7
  # the kinematic FOV must hold enough samples of this coarse 5 x 5 table (13.75 kPa
  # steps): at the paper's 10 deg only 5 neighbours fall inside and the fit is poor
  # (measured, 6 runs each: RMS 2.2-4.2 mm, one run 14.6 mm; at 20 deg 1.5-1.8 mm)
  fov_half_angle_deg: 20.0
  fov_max_deg: 40.0
plant:
  # CI machines are shared: a 0.5 s watchdog (the paper config keeps 0.2 s) so that a
  # scheduling hiccup of the loaded runner is not taken for a frozen control loop
  watchdog_s: 0.5
  # The simulated robot, in absolute terms: calibration changes robot:, never this.
  robot:
    geometry:
      n_chambers: 3
      chamber_inner_radius_mm: 2.0
      chamber_outer_radius_mm: 4.0
      pitch_radius_mm: 5.5
      outer_radius_mm: 11.0
      length_mm: 60.0
      tip_cap_mm: 6.0
    # finer than the model (8 / 8 / 2), as a real robot is finer than any model of it: the
    # model's discretisation error is in every figure (docs/probe.md "The truth's mesh")
    divisions:
      chamber_segments: 8
      axial_layers: 12
      cap_layers: 3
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
  # the truth is solved on every sector (no symmetry copies), 3 x 4 x 4 points and the
  # common-mode layers; read through the sweep's tricubic Hermite interpolant, whose
  # held-out error the truth sweep stores (docs/probe.md "The truth sweep")
  points_per_axis: 4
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
