# The paper's experiment against the model with a 10 % stiffer silicone
# (configs/paper.yaml, plant.shear_modulus_scale 1.1), no calibration: 1152-hexahedron
# robot (paper: 1178), 31 x 31 = 961 FEM samples (Fig. 6), figure-eight tracking on a 30 cm
# sphere (Figs. 8, 9). About 3.5 minutes on two cores; pass --scheduler tcp://HOST:8786 to
# run the sweeps on a Dask cluster. pipelines/paper.yaml is the same experiment against
# the fabricated robot, with the model calibrated first.
# Run from the repository root:  softnav run pipelines/paper_scaled.yaml
name: paper_scaled
config: ../configs/paper.yaml
stages: [mesh, sweep, lookup, track, report]
results: results/paper_scaled
