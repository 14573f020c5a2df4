import gc
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The longest test files (measured with --durations, fast and slow lane), longest first.
#: Under pytest-xdist (.ci/run: -n 2 --dist loadfile) they are handed out first, so that no
#: long file starts last on one worker while the other has nothing left; a file not named
#: here keeps its place after them.
LONG_FILES_FIRST = (
    "tests/integration/test_ci_pipeline.py",
    "tests/integration/test_sweep.py",
    "tests/firmware/test_c_codec.py",
    "tests/verification/test_calibration.py",
    "tests/verification/test_robot_fem.py",
    "tests/rom/test_local.py",
    "tests/verification/test_convergence.py",
    "tests/rom/test_build.py",
    "tests/unit/test_control.py",
    "tests/unit/test_report.py",
    "tests/rom/test_online.py",
    "tests/verification/test_wrap.py",
    "tests/unit/test_view.py",
    "tests/unit/test_pipeline.py",
    "tests/integration/test_track.py",
)


def _threads_shared_between_workers() -> None:
    """On a pytest-xdist worker, MKL/OpenMP/OpenBLAS get ``cores // workers`` threads (the
    sweep executors' rule, softnav.sweep.executors), set before numpy and PARDISO load: the
    workers already fill the cores, and PARDISO's second thread on the ci mesh only spins
    (measured: 1.37 s of CPU per ci solve from rest with 2 threads, 1.00 s with 1, the same
    wall; tests/integration/test_sweep.py 36 s of CPU against 24 s). Variables already set win."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if not workers:
        return
    threads = str(max(1, (os.cpu_count() or 1) // int(workers)))
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(name, threads)


_threads_shared_between_workers()


def _pardiso_library_found_once() -> None:
    """pypardiso looks for the MKL library anew for every solver it makes (ctypes'
    find_library, which runs ldconfig and the C compiler, then a recursive glob of the
    environment): measured 0.33 s of CPU in the process (its subprocesses besides) and
    4.4 s wall at load 20, for each of the many solvers a test run builds. The path
    pypardiso finds is put, once, in the variable it reads first (PYPARDISO_MKL_RT), which
    the test processes and every process they start (workers, CLI runs) inherit."""
    if os.environ.get("PYPARDISO_MKL_RT"):
        return
    try:
        from pypardiso import PyPardisoSolver
    except ImportError:  # not x86_64: SuperLU, nothing to find
        return
    os.environ["PYPARDISO_MKL_RT"] = PyPardisoSolver().libmkl._name


_pardiso_library_found_once()


def pytest_collection_modifyitems(config, items):
    """On an xdist worker, the long files first (the others in collection order)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


@pytest.fixture(autouse=True)
def _gc_state_restored():
    """Every test leaves the collector as it found it: enabled, nothing frozen. A heap left
    frozen (``softnav.plant.server.frozen_heap`` entered and not exited, e.g. by a thread that
    outlives its test) would change what a later test's collections see; it is restored here
    and the test that left it fails, so the cause is named where it is."""
    yield
    frozen, enabled = gc.get_freeze_count(), gc.isenabled()
    if frozen:
        gc.unfreeze()
    if not enabled:
        gc.enable()
    if frozen or not enabled:
        pytest.fail(f"the test left the garbage collector changed: {frozen} objects frozen, enabled={enabled}")


@pytest.fixture(scope="session")
def ci_config():
    from softnav.config import load_config

    return load_config(ROOT / "configs" / "ci.yaml")


@pytest.fixture(scope="session")
def paper_config():
    from softnav.config import load_config

    return load_config(ROOT / "configs" / "paper.yaml")
