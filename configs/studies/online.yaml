# Online FEM (issue 12): the controller's Jacobian on the paper robot against the paper's
# plant (the mu x 1.1 mismatched robot): the paper's fit on the FOV neighbours (eq. 5), the
# sweep's sensitivities interpolated at the current pressures, the reduced model of the
# sweep solved at every step (online), the full FEM in a background process (fem_async,
# the paper's own suggestion). The last two variants run the simulated robot on its own
# reduced model (plant.model: rom) instead of the truth sweep's interpolant. All variants
# share one sweep (with displacements, for the reduced models), one lookup, one truth sweep.
# The reduced models are the local ones (0.18 mm / 0.14 deg at random held-out pressures;
# docs/rom.md); the online Jacobian solves in its own process with a deadline of half the
# control period.
#   softnav study configs/studies/online.yaml --workers 1
name: online
base: ../paper.yaml
mode: list
vary:
  controller.jacobian: [fitted, analytic, online, fem_async, analytic, online]
  plant.model:         [table,  table,    table,  table,     rom,      rom]
fixed:
  sweep.store_displacements: true
stages: [sweep, lookup, track]
results: results/studies/online
