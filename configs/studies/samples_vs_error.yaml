# A question the paper leaves open: how does the tracking error depend on the number of
# pre-computed FEM samples (the paper used 31 x 31 = 961), and do the FEM's exact
# sensitivities (controller.jacobian: analytic, from dpos_du / daxis_du of the nearest
# samples) beat the Jacobian fitted to the FOV neighbours (the paper's eq. 5)?
# The simulated robot (the plant) keeps one dense truth grid for every variant, so only
# the controller's model changes. Variants sharing sweep.points_per_axis share one sweep.
#   softnav study configs/studies/samples_vs_error.yaml [--workers 2] [--scheduler tcp://HOST:8786]
name: samples_vs_error
base: ../ci.yaml
mode: grid
vary:
  sweep.points_per_axis: [5, 9, 17, 31]
  controller.jacobian: [fitted, analytic]
fixed:
  plant.points_per_axis: 25
stages: [sweep, lookup, track]
results: results/studies/samples_vs_error
