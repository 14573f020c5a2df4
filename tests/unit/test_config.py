"""Strict types of every config key: each number, boolean and string of a full config,
replaced by a value of another kind, is refused at that key (never converted)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from softnav.config import Config, Probe, Rom, Tracker, load_config

ROOT = Path(__file__).resolve().parents[2]


def _full_dump(path: Path) -> dict:
    cfg = load_config(path)
    data = cfg.model_dump(mode="json")
    # sections the dump leaves out at their defaults, with every key
    data["probe"], data["calibrate"], data["rom"] = (
        Probe().model_dump(mode="json"),
        cfg.calibrate.model_dump(mode="json") | {"hysteresis": True, "hysteresis_kpa": 0.0, "geometry": []},
        Rom().model_dump(mode="json"),
    )
    data["tracker"] = Tracker(ndi_tool_files=("tip.rom",)).model_dump(mode="json")
    return data


def _leaves(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    elif node is not None:
        yield path, node


def _replaced(data, path, value):
    import copy

    out = copy.deepcopy(data)
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return out


def _wrong_kinds(value):
    """Values of another kind that lax pydantic would have converted to ``value``'s type."""
    if isinstance(value, bool):
        return ["true" if value else "no", int(value)]
    if isinstance(value, int):
        return [str(value), True, float(value) + 0.5]
    if isinstance(value, float):
        return [str(value), True]
    return [1] if isinstance(value, str) else []


@pytest.mark.parametrize("name", ["ci.yaml", "paper_fabricated.yaml"])
def test_every_key_refuses_a_value_of_another_kind(name):
    data = _full_dump(ROOT / "configs" / name)
    assert Config.model_validate(data)  # the full dump itself is valid
    checked = 0
    for path, value in _leaves(data):
        for bad in _wrong_kinds(value):
            with pytest.raises(ValidationError) as err:
                Config.model_validate(_replaced(data, path, bad))
            locs = [e["loc"] for e in err.value.errors()]
            assert tuple(path) in locs, (path, bad, locs)
            checked += 1
    assert checked > 300, checked


def test_the_tracker_section():
    """Checked at the edge: the source, an OpenIGTLink device name (<= 20 printable ASCII
    bytes, the header's field), a polaris without ROM files; a default section stays out
    of dumps (existing configs keep their hashes)."""
    base = load_config(ROOT / "configs" / "ci.yaml")
    assert "tracker" not in base.model_dump(mode="json")
    data = base.model_dump(mode="json")
    for tracker, key in (
        ({"source": "optitrack"}, ("tracker", "source")),
        ({"device_name": "T" * 21}, ("tracker", "device_name")),
        ({"device_name": "Tip To Tracker"}, ("tracker", "device_name")),
        ({"ndi_max_error_mm": 0.0}, ("tracker", "ndi_max_error_mm")),
        ({"ndi_tool": -1}, ("tracker", "ndi_tool")),
        ({"ndi_type": "polaris"}, ("tracker",)),
    ):
        with pytest.raises(ValidationError) as err:
            Config.model_validate({**data, "tracker": tracker})
        assert key in [e["loc"] for e in err.value.errors()], (tracker, err.value.errors())
    lab = load_config(ROOT / "configs" / "lab_ndi.yaml")
    assert lab.tracker.source == "ndi" and lab.robot == load_config(ROOT / "configs" / "paper.yaml").robot
    assert load_config(ROOT / "configs" / "lab_plus.yaml").tracker.source == "igtl"
