# The quick experiment against the simplest mismatched robot: the controller's own model
# with a 10 % stiffer silicone (configs/ci.yaml, plant.shear_modulus_scale 1.1), no
# calibration. A pure gain error, which the closed loop absorbs; kept as the baseline the
# fabricated robot of pipelines/ci.yaml is compared with (about 20 s on 2 cores).
# Run from the repository root:  softnav run pipelines/ci_scaled.yaml
name: ci_scaled
config: ../configs/ci.yaml      # relative to this file
stages: [mesh, sweep, lookup, track, report]
results: results/ci_scaled      # relative to the working directory
