# The paper's experiment in full (1152-hexahedron robot, paper: 1178; 31 x 31 = 961 FEM
# samples, Fig. 6; figure-eight on a 30 cm sphere, Figs. 8, 9) against a simulated robot
# that differs from its model as a fabricated one does (configs/paper_fabricated.yaml:
# Yeoh silicone, per-chamber moulding deviations, mount and tracker registration errors,
# sensor and line errors; docs/probe.md), with the model calibrated to it first (the
# paper's Fig. 7, "fine-tuned FEM model"):
#   probe -> nominal (uncalibrated model: sweep, lookup, closed and open loop) ->
#   calibrate -> sweep, lookup, track, open_loop of the calibrated model -> report.
# Pass --scheduler tcp://HOST:8786 to run the sweeps on a Dask cluster.
# pipelines/paper_scaled.yaml is the uncalibrated experiment against a stiffer copy of the model.
# Run from the repository root:  softnav run pipelines/paper.yaml
name: paper
config: ../configs/paper_fabricated.yaml
stages: [mesh, probe, nominal, calibrate, sweep, lookup, track, open_loop, report]
results: results/paper
