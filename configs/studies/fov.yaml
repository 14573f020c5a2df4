# Kinematic field-of-view half-angle (paper Fig. 3): too narrow leaves too few neighbours
# for the Jacobian fit, too wide averages over a non-linear region. All variants share one
# sweep, one lookup and one truth sweep (only the controller section changes).
#   softnav study configs/studies/fov.yaml
name: fov
base: ../ci.yaml
mode: grid
vary:
  controller.fov_half_angle_deg: [4.0, 7.0, 10.0, 15.0, 20.0, 30.0]
fixed:
  controller.fov_max_deg: 45.0
stages: [sweep, lookup, track]
results: results/studies/fov
