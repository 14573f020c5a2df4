from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def ci_config():
    from softnav.config import load_config

    return load_config(ROOT / "configs" / "ci.yaml")


@pytest.fixture(scope="session")
def paper_config():
    from softnav.config import load_config

    return load_config(ROOT / "configs" / "paper.yaml")
