# configs/studies/online.yaml's Jacobians on the fake clock (track.realtime: false: the same
# firmware and clients, no real time) over four plant seeds (tracker and sensor noise),
# so that the differences between the Jacobians can be told from one run's scatter. The
# fem_async baseline is left out: its background process runs in real time, so on a fake
# clock it would update after a different number of steps than on the robot.
#   softnav study configs/studies/online_replay.yaml --workers 1
name: online_replay
base: ../paper.yaml
mode: grid
vary:
  controller.jacobian: [fitted, analytic, online]
  plant.seed: [0, 1, 2, 3]
fixed:
  sweep.store_displacements: true
  track.realtime: false
stages: [sweep, lookup, track]
results: results/studies/online_replay
