"""Map tiles on Dask workers: ``racjax map --workers N`` / ``--scheduler ADDRESS``.

Imported only when a job asks for workers (``map_workspace(..., workers=N)``,
``scheduler=ADDRESS`` or ``client=CLIENT``); ``dask.distributed`` is the optional extra
``racjax[distributed]``.

What runs where:

* **client** (the process running :func:`racjax.map_workspace`): plans the job, holds the lock,
  writes the journal and the HDF5 file (the single writer, as in a one-process job), submits
  the tiles and shows the progress bar;
* **workers**: a task, :func:`_tiles_task`, is one tile or a few consecutive tiles of the job
  (:func:`tiles_per_task`); for each it evaluates the tile's padded tips and returns its tile
  file (:func:`racjax.maps.tiles.tile_bytes`: the tile's arrays as the final
  file's compressed HDF5 chunks, with checksums, each chunk decoded again and checked), so the
  client only checks the checksums, writes and fsyncs the bytes and copies the chunks into the
  HDF5 file. The job (robot, grid, options: a few kB) is scattered to every worker once; each
  worker builds its tile evaluator (one XLA compilation, or a load from the persistent
  compilation cache of :mod:`racjax._config`) on its first tile of a job and keeps it for the
  next ones.

A tile's result depends only on its tips and the job (padded to one shape), so the map is
bitwise identical to a one-process map of the same job, whatever worker computed which tile.
A worker that dies (killed, out of memory) loses only the tiles it held: the scheduler reruns
them on the other workers (and on the one its nanny restarts), up to Dask's
``distributed.scheduler.allowed-failures`` times per tile. A local cluster
(:func:`cluster`) is closed when the job ends, by an error or Ctrl-C included; the journal keeps
every committed tile, so the same command resumes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
import warnings
from collections.abc import Callable, Iterator
from typing import Any

from . import mapfile
from .job import MapJob
from .tiles import TileFetch, evaluator, tile_bytes, tile_input

#: the worker environment of a local cluster: one thread per worker for BLAS (the workers are
#: the parallelism); set before the worker imports JAX. XLA_FLAGS: see :func:`worker_env`.
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
#: XLA's Eigen thread pool off in the workers (one thread each), as racjax sets it in-process
WORKER_XLA_FLAG = "--xla_cpu_multi_thread_eigen=false"


def worker_env() -> dict[str, str]:
    """The environment of a local cluster's workers: :data:`WORKER_ENV` and ``XLA_FLAGS`` =
    this process's ``XLA_FLAGS`` (if any) plus :data:`WORKER_XLA_FLAG` unless they set that
    option. The workers compile with the client's XLA options, so a tile's bits do not depend
    on which process computed it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        flags = f"{flags} {WORKER_XLA_FLAG}".strip()
    return {**WORKER_ENV, "XLA_FLAGS": flags}


#: tasks in flight per worker thread (one running, one queued: no idle gap between tiles)
IN_FLIGHT_PER_THREAD = 2
#: tiles per task at most: a task of several tiles pays Dask's per-task work (scheduling, the
#: result's transfer and release: several ms of CPU on the worker and on the client) once, which
#: matters for the fused kernel's ~10 ms tiles ...
MAX_TILES_PER_TASK = 4
#: ... but a job keeps at least this many tasks per worker thread (balance; a lost worker
#: costs few tiles): jobs of few tiles, or of slow tiles on many workers, run a tile per task
MIN_TASKS_PER_THREAD = 8
#: the malloc setting Dask's nanny gives the worker processes by default (unset for our local
#: clusters, see :func:`cluster`)
NANNY_MALLOC = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
#: seconds to wait for a scheduler given by address
CONNECT_TIMEOUT = 30
#: tries to start a local cluster: a worker that dies while the cluster starts (killed, out of
#: memory) fails the whole start (Dask: "Nanny failed to start"), so it is retried once
START_ATTEMPTS = 2
MISSING = (
    "dask.distributed is not installed: pip install 'racjax[distributed]' "
    "(needed for --workers / --scheduler)"
)


class DistributedUnavailable(ImportError):
    """``dask.distributed`` is missing (the message says how to install it)."""


class ClusterStartError(RuntimeError):
    """A local Dask cluster did not start, :data:`START_ATTEMPTS` times (a worker process died
    while starting, for instance); one line saying so. The job's journal is kept: the same
    command resumes."""


def require_distributed():
    """The ``distributed`` module, or :class:`DistributedUnavailable` with a one-line message."""
    try:
        import distributed
    except ImportError:
        raise DistributedUnavailable(MISSING) from None
    return distributed


@contextlib.contextmanager
def cluster(
    workers: int | None = None, scheduler: str | None = None, client: Any = None
) -> Iterator[Any]:
    """A ``distributed.Client`` for a job: ``client`` as given (left open), one connected to
    ``scheduler`` (``tcp://HOST:PORT``; closed at the end, the cluster left running), or a new
    local cluster of ``workers`` single-threaded worker processes (closed at the end, workers
    stopped).

    Raises ValueError for a bad combination or count or an unreachable scheduler,
    DistributedUnavailable without dask.
    """
    given = sum(x is not None for x in (workers, scheduler, client))
    if given != 1:
        raise ValueError("give exactly one of workers, scheduler and client")
    if client is not None:
        yield client
        return
    distributed = require_distributed()
    if scheduler is not None:
        if not isinstance(scheduler, str) or not scheduler.strip():
            raise ValueError(f"scheduler {scheduler!r}: expected an address like tcp://HOST:PORT")
        try:
            c = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise ValueError(
                f"scheduler {scheduler}: cannot connect ({str(exc).splitlines()[0]})"
            ) from None
        with c:
            yield c
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers = {workers!r}: need an integer >= 1")
    import dask

    with (
        # glibc's dynamic malloc thresholds in the worker processes: Dask's nanny sets
        # MALLOC_TRIM_THRESHOLD_=65536 before it spawns a worker (to return memory to the OS
        # early), which also fixes the mmap threshold at 128 kB, so every large XLA buffer of a
        # tile is mapped, faulted in and unmapped again: measured twice the CPU per tile of the
        # fused kernel (tests: scripts/map_benchmark.py --workers; docs/distributed.md)
        dask.config.set({NANNY_MALLOC: None}),
        _local_cluster(distributed, workers) as local,
        distributed.Client(local) as c,
    ):
        yield c


def _local_cluster(distributed: Any, workers: int) -> Any:
    """A started ``LocalCluster`` of ``workers`` single-threaded worker processes (a context
    manager: closed on exit). A start that fails (a worker killed while it starts: "Nanny
    failed to start", a timeout) is retried, :data:`START_ATTEMPTS` tries in all, then
    :class:`ClusterStartError` names the last failure in one line."""
    failure = ""
    for _ in range(START_ATTEMPTS):
        try:
            with warnings.catch_warnings():
                # the scheduler's HTTP server (no dashboard; nobody here reads it) moves off a
                # busy port 8787 to a free one: not worth a warning on the user's terminal
                warnings.filterwarnings("ignore", r"Port \d+ is already in use", UserWarning)
                return distributed.LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    env=worker_env(),
                    silence_logs=logging.CRITICAL,  # failures are reported by the job itself
                )
        except (RuntimeError, OSError, TimeoutError) as exc:  # LocalCluster closed itself
            failure = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    raise ClusterStartError(
        f"the local Dask cluster of {workers} worker{'s' if workers > 1 else ''} did not "
        f"start ({START_ATTEMPTS} tries; {failure}); check the memory and process limits, "
        "or run with fewer --workers or none"
    )


class DaskTiles:
    """The tiles of a job computed as Dask tasks (the runner's tile source, like
    :class:`racjax.maps.tiles.InProcessTiles`).

    :meth:`run` yields ``(k, fetch)`` as tiles finish, in any order; ``fetch()`` returns tile
    k's file (bytes). A task computes up to :data:`MAX_TILES_PER_TASK` tiles (consecutive in
    ``todo``; :func:`tiles_per_task`). At most :data:`IN_FLIGHT_PER_THREAD` tasks per worker
    thread are in flight, so results never pile up on the workers. ``tile_hook(count, k)`` is
    called (on the client) before tile k is submitted (with its task). Leaving :meth:`run`
    early (an error, Ctrl-C) cancels the tasks still in flight.
    """

    def __init__(
        self,
        client: Any,
        job: MapJob,
        kernel: Callable | None = None,
        tile_hook: Callable[[int, int], None] | None = None,
    ):
        self.client = client
        self.tile_hook = tile_hook
        # the job, the test kernel and this process's deflate level, sent once to every worker
        # (not with every task)
        payload = (job, kernel, mapfile.GZIP_LEVEL)
        [self.payload] = client.scatter([payload], broadcast=True, hash=False)
        # the job and this run: the cancellations of an earlier, interrupted run of the same
        # job on the same cluster (asynchronous) must not reach this run's tasks
        self.key = f"racjax-tile-{job.fingerprint[:12]}-{uuid.uuid4().hex[:8]}"

    def run(self, todo: list[int]) -> Iterator[tuple[int, TileFetch]]:
        distributed = require_distributed()
        threads = max(1, sum(self.client.nthreads().values()))
        window = max(2, IN_FLIGHT_PER_THREAD * threads)
        per_task = tiles_per_task(len(todo), threads)
        queue = [todo[i : i + per_task] for i in range(0, len(todo), per_task)][::-1]
        futures: dict = {}
        done = distributed.as_completed(with_results=True)  # gathered in the background
        count = 0

        def submit() -> None:
            nonlocal count
            group = queue.pop()
            for k in group:
                if self.tile_hook is not None:
                    self.tile_hook(count, k)
                count += 1
            key = f"{self.key}-{'-'.join(map(str, group))}"  # the key names its tiles
            future = self.client.submit(_tiles_task, self.payload, group, key=key, pure=False)
            futures[future.key] = (future, group)
            done.add(future)

        try:
            while queue and len(futures) < window:
                submit()
            for future, results in done:  # a tile's error re-raised; KilledWorker after retries
                _, group = futures.pop(future.key)
                future.release()
                if queue:
                    submit()
                for k, data in zip(group, results, strict=True):
                    yield k, _returns(data)
        finally:
            if futures:
                self.client.cancel([f for f, _ in futures.values()], force=True)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.cancel([self.payload], force=True)


def tiles_per_task(tiles: int, threads: int) -> int:
    """Tiles per task for a job of ``tiles`` tiles on ``threads`` worker threads: as many as
    keep :data:`MIN_TASKS_PER_THREAD` tasks per thread, from 1 to :data:`MAX_TILES_PER_TASK`."""
    return max(1, min(MAX_TILES_PER_TASK, tiles // (MIN_TASKS_PER_THREAD * max(1, threads))))


def _returns(data: bytes) -> TileFetch:
    return lambda: data


#: per worker process: the evaluator of the last job seen (fingerprint, tile) -> evaluate
_EVALUATORS: dict = {}


def _tiles_task(payload: tuple[MapJob, Callable | None, int], group: list[int]) -> list[bytes]:
    """On a worker: the tiles ``group`` of the job, their tile files
    (:func:`racjax.maps.tiles.tile_bytes`), in order; the kernel of the next tile is dispatched
    before the current one is encoded."""

    job, kernel, level = payload
    ident = (job.fingerprint, job.tile, job.chunk, kernel is not None, os.getpid())
    cached = _EVALUATORS.get(ident)
    if cached is None:
        _EVALUATORS.clear()
        cached = _EVALUATORS[ident] = (evaluator(job, kernel), job.slices)
    evaluate, slices = cached
    fetches = []
    for k in group:  # all dispatched (XLA runs them asynchronously), then encoded in turn
        fetches.append(evaluate(tile_input(job, slices[k])))
    return [tile_bytes(job, k, slices[k], f, level) for k, f in zip(group, fetches, strict=True)]
