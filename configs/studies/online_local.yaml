# Online FEM (issue 12), the live plant on the local reduced model (rom.kind: local,
# docs/rom.md): the paper robot tracked with the sweep's sensitivities (analytic) against
# the paper's plant (the mu x 1.1 mismatched robot) solving its own local reduced model
# (plant.model: rom; 0.17 mm / 0.12 deg from its FEM at random held-out pressures on the
# paper robot), in real time. The online Jacobian is not run on the local model: its solve
# (75-95 ms) is longer than the 50 ms control step.
#   softnav study configs/studies/online_local.yaml --workers 1
name: online_local
base: ../paper.yaml
mode: list
vary:
  controller.jacobian: [analytic]
  plant.model:         [rom]
fixed:
  sweep.store_displacements: true
  rom.kind: local
stages: [sweep, lookup, track]
results: results/studies/online_local
