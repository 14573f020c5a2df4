"""Where sweep tasks run: in-process, local worker processes, or a Dask cluster.

All three expose ``submit(task) -> handle`` and ``wait_any(timeout) -> list[(handle, result)]``
(a task is a chain of grid points, see ``softnav.sweep.worker.solve_chain``)
so the runner's scheduling logic is the same everywhere.

Threads: each worker process gets ``cores // workers`` BLAS/MKL/OpenMP threads (set in
the environment before the spawned interpreter loads numpy and PARDISO), so that the
workers never oversubscribe the cores. ``benchmarks/bench_sweep.py`` measures the splits.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing as mp
import os
from collections.abc import Iterator

from softnav._optional import require
from softnav.errors import InputError
from softnav.sweep.worker import solve_chain

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def thread_limits(threads: int) -> Iterator[None]:
    """The MKL/OpenMP/OpenBLAS thread counts of the environment set to ``threads`` while the
    block runs (a process spawned inside it reads them before it loads numpy), then restored."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    try:
        for v in THREAD_VARS:
            os.environ[v] = str(threads)
        yield
    finally:
        for v, val in saved.items():
            if val is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = val


#: the niceness of the live models' solver processes (the rom plant's, the online
#: Jacobian's, fem_async's): below the control loop and the simulated device's tick
BACKGROUND_NICENESS = 5


def lower_priority(increment: int = BACKGROUND_NICENESS) -> None:
    """Lower this process's CPU priority by ``increment`` (a background solver of a
    real-time run: on 2 cores, the loop, the device's 2 ms tick and two solver processes
    compete, and the tick must win); a no-op where the OS has no nice()."""
    with contextlib.suppress(AttributeError, OSError):  # not POSIX: no nice()
        os.nice(increment)


def start_solver_process(target, args: tuple, name: str, what: str, timeout_s: float, error=RuntimeError):
    """(process, connection, its first message) of a live model's solver process: spawned
    with one BLAS thread running ``target(child_connection, *args)`` (a daemon), after its
    first message (its "ready"); ``error(...)`` naming ``what`` if none came within
    ``timeout_s``. The rom plant's, the online Jacobian's and fem_async's processes."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    conn, child = ctx.Pipe()
    with thread_limits(1):
        proc = ctx.Process(target=target, args=(child, *args), daemon=True, name=name)
        proc.start()
    child.close()
    if not conn.poll(timeout_s):
        stop_solver_process(proc, conn)
        raise error(f"{what} did not start within {timeout_s} s")
    try:
        first = conn.recv()
    except EOFError:  # it died before its "ready" (its traceback is on stderr)
        stop_solver_process(proc, conn)
        raise error(f"{what} exited before it was ready (exit code {proc.exitcode})") from None
    return proc, conn, first


def newest_request(conn):
    """In a solver process: the newest request on ``conn`` (waiting for one; older ones
    still queued are dropped, only the newest pressures count); None asks it to stop, and
    so does a closed connection (the parent has gone)."""
    try:
        msg = conn.recv()
        while conn.poll():
            msg = conn.recv()
    except (EOFError, OSError):
        return None
    return msg


def stop_solver_process(proc, conn) -> None:
    """Ask a solver process to stop (None on its connection), join it (terminate after 5 s)
    and close the connection; a process already gone is fine."""
    with contextlib.suppress(OSError, ValueError):  # the process and its pipe already gone
        conn.send(None)
    proc.join(timeout=5.0)
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=5.0)
    conn.close()


def cpu_count() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


class SerialExecutor:
    """Runs each task at submission, in this process (``--workers 0``)."""

    name = "serial"
    workers = 1

    def __init__(self):
        self._done = []

    def submit(self, task):
        """Solve ``task`` now; a handle for :meth:`wait_any`."""
        handle = object()
        self._done.append((handle, solve_chain(task)))
        return handle

    def wait_any(self, timeout=None):
        """Every (handle, result) solved since the last call."""
        done, self._done = self._done, []
        return done

    def close(self, cancel: bool = False):
        """Drop the uncollected results."""
        self._done = []


class ProcessExecutor:
    """Runs tasks on ``workers`` spawned local processes, each with its share of the threads."""

    name = "process"

    def __init__(self, workers: int, threads: int | None = None):
        self.workers = workers
        threads = threads or max(1, cpu_count() // workers)
        with thread_limits(threads):
            self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
            # start the interpreters now, while the environment holds the thread limits
            list(self.pool.map(_warm, range(workers)))
        self.pending: set = set()

    def submit(self, task):
        """Queue ``task`` on the pool; its future."""
        fut = self.pool.submit(solve_chain, task)
        self.pending.add(fut)
        return fut

    def wait_any(self, timeout=None):
        """(future, result) of the tasks finished within ``timeout`` s (at least one unless it expires)."""
        done, self.pending = cf.wait(self.pending, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self, cancel: bool = False):
        """Shut the pool down (``cancel``: drop the queued tasks)."""
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


def _warm(_):
    return os.getpid()


class DaskExecutor:
    """Runs tasks on an existing dask.distributed cluster (``dask scheduler`` /
    ``dask worker ADDRESS --nthreads 1``), or on a given Client."""

    name = "dask"

    def __init__(self, address: str | None = None, client=None, timeout_s: float = 10.0):
        Client = require("dask.distributed", "cluster", "the Dask scheduler (--scheduler)").Client

        if client is None:
            try:
                client = Client(address, timeout=timeout_s)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"--scheduler {address}: cannot reach the Dask scheduler ({exc})") from None
            self._own = True
        else:
            self._own = False
        self.client = client
        self.workers = max(1, len(client.scheduler_info().get("workers", {})))
        self.pending: set = set()

    def submit(self, task):
        """Submit ``task`` to the cluster; its future."""
        fut = self.client.submit(solve_chain, task, pure=False)
        self.pending.add(fut)
        return fut

    def wait_any(self, timeout=None):
        """(future, result) of the tasks finished within ``timeout`` s; none if it expires."""
        from dask.distributed import wait

        try:
            res = wait(list(self.pending), timeout=timeout, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return []
        self.pending = set(res.not_done)
        return [(f, f.result()) for f in res.done]

    def close(self, cancel: bool = False):
        """Cancel the pending tasks if asked; close the client if this executor made it."""
        if cancel and self.pending:
            self.client.cancel(list(self.pending))
        if self._own:
            self.client.close()


@contextlib.contextmanager
def executor_for(executor=None, workers: int | None = None, scheduler: str | None = None):
    """``executor`` as it is (its owner closes it), or one made by :func:`make_executor` for
    the block and closed after it (its queued tasks cancelled when the block raises)."""
    if executor is not None:
        yield executor
        return
    made = make_executor(workers, scheduler)
    try:
        yield made
    except BaseException:
        made.close(cancel=True)
        raise
    made.close()


def make_executor(workers: int | None = None, scheduler: str | None = None, client=None):
    """The executor for the run: Dask with a ``client`` or ``scheduler``, else serial for
    ``workers`` = 0 and local processes otherwise (default: one per core)."""
    if client is not None or scheduler:
        return DaskExecutor(scheduler, client=client)
    n = workers if workers is not None else cpu_count()
    if n < 0:
        raise InputError(f"--workers {n}: must be 0 (in-process) or a positive number")
    if n <= 1:
        return SerialExecutor() if n == 0 else ProcessExecutor(1)
    return ProcessExecutor(n)
