# The quick version of the paper's experiment, against a simulated robot that differs from
# its model as a fabricated one does (configs/ci_fabricated.yaml: Yeoh silicone, seeded
# per-chamber moulding deviations, a tilted mount, a mis-registered EM tracker with a coil
# offset, pressure-sensor and line errors; docs/probe.md), with the model calibrated first:
#   probe      a space-filling calibration run over the pump protocol
#   nominal    the uncalibrated model: its sweep, lookup, closed- and open-loop runs
#   calibrate  the model and the registration fitted to the probe (calibrated.yaml)
#   sweep, lookup, track, open_loop   the calibrated model's table, closed and open loop
#   report     Figs. 6-9, the four runs side by side (stats.json *_nominal, *_calibrated)
# Run from the repository root:  softnav run pipelines/ci.yaml
name: ci
config: ../configs/ci_fabricated.yaml   # relative to this file
stages: [mesh, probe, nominal, calibrate, sweep, lookup, track, open_loop, report]
results: results/ci                     # relative to the working directory
