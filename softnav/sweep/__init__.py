"""The FEM sweep over the pressure grid: grid and symmetry (pure), the per-point task,
executors (serial, local processes, Dask), and the resumable runner."""
