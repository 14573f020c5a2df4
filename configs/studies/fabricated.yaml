# The fabricated robot, one deviation family at a time and all together (issue 13): each
# variant probes its simulated robot, calibrates the model to it, and tracks the
# figure-eight closed- and open-loop with the nominal and the calibrated model.
#   softnav study configs/studies/fabricated.yaml
# The base is configs/ci_fabricated.yaml (the model: configs/ci.yaml's Neo-Hookean robot).
# "none" is the model's own body (Neo-Hooke, mu 0.038 MPa, nominal geometry) on an ideal
# rig: what is left there is the hysteresis, the pump dynamics and the tracker noise,
# which every variant keeps. Each other variant adds one family to "none" (the magnitudes
# are the documented defaults of plant.deviations, docs/probe.md); "all" is pipelines/ci.yaml.
name: fabricated
base: ../ci_fabricated.yaml
mode: list
labels: [none, law, chambers, mount, tracker, pump, all]
vary:
  plant.robot.material:
    - &nh {shear_modulus_mpa: 0.038, bulk_modulus_mpa: 19.0, density_kg_m3: 1070.0}
    - &yeoh {law: yeoh, c10_mpa: 0.0205, c20_mpa: 0.0009, c30_mpa: -0.00000475, bulk_modulus_mpa: 20.5, density_kg_m3: 1070.0}
    - *nh
    - *nh
    - *nh
    - *nh
    - *yeoh
  plant.deviations:
    - &ideal {chamber_radius_sd_mm: 0.0, wall_sd_mm: 0.0, chamber_position_sd_mm: 0.0, wrap_pitch_sd_mm: 0.0,
              mount_tilt_deg: [0, 0, 0], mount_offset_mm: [0, 0, 0], registration_rotation_deg: [0, 0, 0],
              registration_translation_mm: [0, 0, 0], coil_offset_mm: 0.0, sensor_gain_sd: 0.0,
              sensor_offset_sd_kpa: 0.0, tubing_compliance_mm3_per_kpa: 0.0, trapped_air_mm3: 0.0}
    - *ideal
    - {chamber_radius_sd_mm: 0.1, wall_sd_mm: 0.1, chamber_position_sd_mm: 0.15, wrap_pitch_sd_mm: 0.05,
       mount_tilt_deg: [0, 0, 0], mount_offset_mm: [0, 0, 0], registration_rotation_deg: [0, 0, 0],
       registration_translation_mm: [0, 0, 0], coil_offset_mm: 0.0, sensor_gain_sd: 0.0,
       sensor_offset_sd_kpa: 0.0, tubing_compliance_mm3_per_kpa: 0.0, trapped_air_mm3: 0.0}
    - {chamber_radius_sd_mm: 0.0, wall_sd_mm: 0.0, chamber_position_sd_mm: 0.0, wrap_pitch_sd_mm: 0.0,
       registration_rotation_deg: [0, 0, 0],
       registration_translation_mm: [0, 0, 0], coil_offset_mm: 0.0, sensor_gain_sd: 0.0,
       sensor_offset_sd_kpa: 0.0, tubing_compliance_mm3_per_kpa: 0.0, trapped_air_mm3: 0.0}
    - {chamber_radius_sd_mm: 0.0, wall_sd_mm: 0.0, chamber_position_sd_mm: 0.0, wrap_pitch_sd_mm: 0.0,
       mount_tilt_deg: [0, 0, 0], mount_offset_mm: [0, 0, 0], sensor_gain_sd: 0.0,
       sensor_offset_sd_kpa: 0.0, tubing_compliance_mm3_per_kpa: 0.0, trapped_air_mm3: 0.0}
    - {chamber_radius_sd_mm: 0.0, wall_sd_mm: 0.0, chamber_position_sd_mm: 0.0, wrap_pitch_sd_mm: 0.0,
       mount_tilt_deg: [0, 0, 0], mount_offset_mm: [0, 0, 0], registration_rotation_deg: [0, 0, 0],
       registration_translation_mm: [0, 0, 0], coil_offset_mm: 0.0}
    - {}
stages: [mesh, probe, nominal, calibrate, sweep, lookup, track, open_loop, report]
results: results/studies/fabricated
