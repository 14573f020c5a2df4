# The documentation site: `pip install ".[docs]"`, then `mkdocs serve` (or
# `mkdocs build --strict`, as CI does). The API pages render the docstrings (numpydoc).
site_name: softnav
site_description: FEM-based control of a fluidic soft manipulator for intracavitary navigation
docs_dir: docs
strict: true
nav:
  - Home: index.md
  - Architecture: architecture.md
  - Pipelines: pipelines.md
  - Model: model.md
  - Sweep: sweep.md
  - Controller: controller.md
  - Track: track.md
  - Protocol: protocol.md
  - Probe: probe.md
  - Calibration: calibration.md
  - Reduced model: rom.md
  - View and teleop: view.md
  - The run in 3D Slicer: slicer.md
  - Bringing up a real rig: lab.md
  - Schema: schema.md
  - API:
      - softnav.config: api/config.md
      - softnav.errors, softnav.hashing: api/errors.md
      - softnav.geometry: api/geometry.md
      - softnav.mesh: api/mesh.md
      - softnav.fem: api/fem.md
      - softnav.sweep: api/sweep.md
      - softnav.lookup: api/lookup.md
      - softnav.control: api/control.md
      - softnav.plant: api/plant.md
      - softnav.io: api/io.md
      - softnav.rom: api/rom.md
      - softnav.calibrate: api/calibrate.md
      - softnav.stages: api/stages.md
      - softnav.pipeline: api/pipeline.md
      - softnav.report: api/report.md
      - softnav.view: api/view.md
      - softnav.cli: api/cli.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_submodules: true
            show_source: false
            members_order: source
            heading_level: 2
            show_root_heading: false
