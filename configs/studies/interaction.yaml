# The robot meeting the world (issue 29): a payload on the tip (0, 1, 2, 5 g) and the
# cavity wall next to the body, each with and without the tip force estimated online
# (controller.load_estimation, which also keeps the estimated wall force below
# controller.max_contact_force_n in the QP and stops safe above it).
#   softnav study configs/studies/interaction.yaml
# The simulated robot solves its own full FEM model at every new state with the payload's
# weight on the tip face and the body's outer surface in contact with the cavity
# (plant.contact: fake clock only). The model is calibrated (plant.shear_modulus_scale 1.0:
# the plant's body is the controller's), so what the estimate reads is the load, not a
# stiffness mismatch. "lumen": a 600 mm sphere whose centre lies 286 mm off the axis, so its
# wall passes 1.5-3 mm from the body's side at rest (on the -x side, towards which chamber 1
# bends): the figure-eight's -x half presses the body on it. "free": the ci sphere (the
# body never touches). Without the estimate the tracker monitor stops the run when the
# wall holds the tip (innovation_drift: the tracker's pose parts from the model's); the
# "ungated" runs open that gate (track.innovation_gate 1000) to see the wall force without
# a limit; the "50mN" runs lower the limit to 0.05 N, below the push the path asks for, so
# the QP's force row binds.
name: interaction
base: ../ci.yaml
mode: list
labels: [free_0g, free_5g, lumen_0g, lumen_1g, lumen_2g, lumen_5g,
         lumen_0g_est, lumen_1g_est, lumen_2g_est, lumen_5g_est,
         lumen_0g_ungated, lumen_5g_ungated, lumen_0g_est_50mN, lumen_5g_est_50mN]
vary:
  cavity:
    - &free {shape: sphere, diameter_mm: 300.0, center_mm: [0.0, 0.0, 100.0]}
    - *free
    - &lumen {shape: sphere, diameter_mm: 600.0, center_mm: [286.0, 0.0, 30.0]}
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
    - *lumen
  plant.tip_load.mass_g:          [0.0, 5.0, 0.0, 1.0, 2.0, 5.0, 0.0, 1.0, 2.0, 5.0, 0.0, 5.0, 0.0, 5.0]
  controller.load_estimation:     [true, true, false, false, false, false, true, true, true, true, false, false, true, true]
  controller.max_contact_force_n: [0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.05, 0.05]
  track.innovation_gate:          [4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 1000.0, 1000.0, 4.0, 4.0]
fixed:
  plant.contact: true
  plant.shear_modulus_scale: 1.0
  track.realtime: false
stages: [sweep, lookup, track]
results: results/studies/interaction
