"""The developer tooling agrees with itself: pre-commit runs the dev extra's ruff, and the
package ships its PEP 561 marker."""

import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def _dev_pins() -> dict[str, str]:
    """{package: version} of the dev extra's exact pins."""
    dev = _pyproject()["project"]["optional-dependencies"]["dev"]
    return dict(req.split("==") for req in dev if "==" in req)


def _hooks() -> dict[str, dict]:
    cfg = yaml.safe_load((ROOT / ".pre-commit-config.yaml").read_text(encoding="utf-8"))
    return {hook["id"]: hook for repo in cfg["repos"] for hook in repo["hooks"]}


def test_pre_commit_runs_the_dev_extras_ruff_and_mypy():
    pins, hooks = _dev_pins(), _hooks()
    assert {"ruff", "mypy"} <= set(pins), pins
    for hook_id in ("ruff-check", "ruff-format"):
        assert hooks[hook_id]["additional_dependencies"] == [f"ruff=={pins['ruff']}"], hook_id
    # mypy's verdict depends on the installed dependencies: it runs from the dev environment
    # (where the dev extra pinned it) on the files of [tool.mypy], not on the staged ones
    mypy = hooks["mypy"]
    assert mypy["language"] == "system" and mypy["entry"].split()[0] == "mypy"
    assert mypy["pass_filenames"] is False


def test_package_ships_py_typed():
    assert (ROOT / "softnav" / "py.typed").is_file()
    assert "py.typed" in _pyproject()["tool"]["setuptools"]["package-data"]["softnav"]
