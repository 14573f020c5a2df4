# Small, fast version of the paper's experiment (coarse mesh, 5 x 5 grid, short path).
# Run from the repository root:  softnav run pipelines/ci.yaml
name: ci
config: ../configs/ci.yaml      # relative to this file
stages: [mesh, sweep, lookup, track, report]
results: results/ci             # relative to the working directory
