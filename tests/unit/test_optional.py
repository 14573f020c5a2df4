"""The optional dependencies (pyproject.toml extras): a missing one is one line naming the
extra (InputError, exit 2) wherever softnav imports it, and neither ``import softnav`` nor
the command line nor any stage imports one at module level."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from softnav._optional import require
from softnav.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
#: the modules of the extras cluster, video, verify, teleop and lab
OPTIONAL = (
    "felupe",
    "tensortrax",
    "dask",
    "distributed",
    "imageio_ffmpeg",
    "pygame",
    "pyigtl",
    "sksurgerynditracker",
    "ndicapy",
)


def _missing(monkeypatch, *modules: str) -> None:
    """Make ``import module`` fail as if it were not installed (None in sys.modules makes
    the import system raise ModuleNotFoundError naming it)."""
    for m in modules:
        monkeypatch.setitem(sys.modules, m, None)


def test_require_returns_the_module_or_one_line_naming_the_extra(monkeypatch):
    import json

    assert require("json", "none", "a test") is json
    _missing(monkeypatch, "dask.distributed")
    with pytest.raises(InputError) as err:
        require("dask.distributed", "cluster", "the Dask scheduler")
    msg = str(err.value)
    assert msg == "softnav: the Dask scheduler needs the cluster extra: pip install 'softnav[cluster]'"
    assert "\n" not in msg


def test_require_does_not_hide_a_broken_installed_module(monkeypatch, tmp_path):
    """An ImportError inside an installed module (here: it imports a missing module of
    its own) is not reported as the extra missing."""
    (tmp_path / "softnav_probe_pkg.py").write_text("import softnav_no_such_module\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="softnav_no_such_module"):
        require("softnav_probe_pkg", "video", "a test")


def test_the_dask_executor_names_the_cluster_extra(monkeypatch):
    from softnav.sweep.executors import DaskExecutor

    _missing(monkeypatch, "dask", "dask.distributed", "distributed")
    with pytest.raises(InputError, match=r"needs the cluster extra: pip install 'softnav\[cluster\]'"):
        DaskExecutor("tcp://127.0.0.1:1")


def test_an_mp4_names_the_video_extra(monkeypatch, tmp_path):
    from softnav.view.render import write_video

    _missing(monkeypatch, "imageio_ffmpeg")
    renderer = SimpleNamespace(n_frames=1)  # the writer is imported before any frame is drawn
    with pytest.raises(InputError, match=r"needs the video extra: pip install 'softnav\[video\]'"):
        write_video(renderer, tmp_path / "v.mp4", 10.0)  # type: ignore[arg-type]
    assert not (tmp_path / "v.mp4").exists()


def test_the_felupe_reference_model_names_the_verify_extra(monkeypatch, ci_config):
    from softnav.fem.felupe_model import FelupeModel, felupe_law
    from softnav.mesh.build import build_mesh

    _missing(monkeypatch, "felupe")
    with pytest.raises(InputError, match=r"needs the verify extra: pip install 'softnav\[verify\]'"):
        FelupeModel.build(build_mesh(ci_config.robot), ci_config.robot, ci_config.solver)
    monkeypatch.delitem(sys.modules, "felupe")
    pytest.importorskip("felupe")
    _missing(monkeypatch, "tensortrax")
    yeoh = SimpleNamespace(law="yeoh", c10_mpa=0.02, c20_mpa=0.001, c30_mpa=0.0)
    with pytest.raises(InputError, match="felupe's yeoh law needs the verify extra"):
        felupe_law(yeoh)


def test_the_gamepad_names_the_teleop_extra(monkeypatch):
    from softnav.control.teleop import GamepadInput

    _missing(monkeypatch, "pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # what the constructor sets without a display
    with pytest.raises(InputError, match=r"--input gamepad needs the teleop extra: pip install 'softnav\[teleop\]'"):
        GamepadInput()


def test_the_lab_devices_name_the_lab_extra(monkeypatch):
    from softnav.plant.trackers import IgtlTracker, NdiTracker
    from softnav.view.igtl_publish import IgtlPublisher

    _missing(monkeypatch, "pyigtl")
    lab = r"needs the lab extra: pip install 'softnav\[lab\]'"
    with pytest.raises(InputError, match=lab):
        IgtlTracker("127.0.0.1", 1).hello()
    with pytest.raises(InputError, match=lab):
        IgtlPublisher(0)
    _missing(monkeypatch, "sksurgerynditracker", "sksurgerynditracker.nditracker")
    with pytest.raises(InputError, match=r"the NDI tracker \(tracker.source: ndi\) needs the lab extra"):
        NdiTracker({"tracker type": "aurora"}).hello()


def test_no_optional_module_is_imported_by_softnav_its_cli_or_its_stages():
    """In a fresh interpreter: import softnav, the CLI, every stage and the modules that
    use an extra, and run ``softnav --help``; none of the extras' modules is loaded."""
    code = (
        "import sys, importlib\n"
        "import softnav, softnav.cli\n"
        "from typer.testing import CliRunner\n"
        "from softnav.stages import STAGES\n"
        "for m in ('softnav.pipeline.study', 'softnav.sweep.executors', 'softnav.view.render',\n"
        "          'softnav.control.teleop', 'softnav.fem.felupe_model', 'softnav.plant.trackers',\n"
        "          'softnav.plant.igtl', 'softnav.view.igtl_publish'):\n"
        "    importlib.import_module(m)\n"
        "for s in STAGES.values():\n"
        "    importlib.import_module(type(s).__module__)\n"
        "assert CliRunner().invoke(softnav.cli.app, ['--help']).exit_code == 0\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {OPTIONAL!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
