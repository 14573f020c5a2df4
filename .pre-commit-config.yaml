# The checks .ci/run starts with, on every commit: `pip install pre-commit && pre-commit install`
# (once per clone, in the environment of `pip install -e .[dev]`). `pre-commit run --all-files` runs them
# on the whole tree.
#
# ruff runs in an environment of its own at the dev extra's pin (pyproject.toml); mypy runs from the dev
# environment itself (language: system), because its result depends on the installed numpy, pydantic
# (the pydantic.mypy plugin) and the other typed dependencies. tests/unit/test_tooling.py keeps the
# ruff pin here equal to the dev extra's.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        types_or: [python, pyi]
        require_serial: true
      - id: mypy
        name: mypy
        # the files and options of [tool.mypy] in pyproject.toml, whatever was staged
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
        require_serial: true
