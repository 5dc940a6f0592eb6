"""Running a map job: the lock, the journal, the tile loop, the final file.

:func:`map_workspace` = :func:`racjax.maps.job.plan_map` (validation, identity, tile plan,
estimates; nothing written) + :func:`run_job`:

1. refusals that need the disk but write nothing: a link or FIFO at the output (never
   replaced), an output holding another map (or this complete one: nothing to do), a job that
   cannot fit in the free space (crediting what its journal already holds);
2. ``OUT.lock`` taken (:class:`racjax.maps.store.JobLock`: never through a link, never a file
   that is not a racjax lock) before anything is created, truncated or deleted, so a second
   job on the same output is refused and the first one is untouched;
3. the journal ``OUT.partial/`` opened (same job: every finished tile verified, damaged ones
   recomputed; another job, a damaged journal or a regular file: refused unless
   ``overwrite``; racjax's debris: removed; a link or anything else that is not racjax's:
   refused, overwrite or not, :func:`_open_journal`) or created;
4. the tile loop: a tile source (:mod:`racjax.maps.tiles`) computes the tiles
   (:class:`InProcessTiles`: in this process,
   the kernel of tile k + 1 dispatched asynchronously while the writer fetches tile k; or
   :class:`racjax.maps.distributed.DaskTiles`: as tasks on Dask workers, ``workers=`` /
   ``scheduler=`` / ``client=``), each tile encoded where it was computed (its tile file: the
   arrays as compressed HDF5 chunks with checksums), and a writer thread in this process
   commits each to the journal and copies its chunks into the final file (this process is the
   only writer);
5. :class:`racjax.maps.store.Assembler` (the HDF5 file, written tile by tile from the
   committed tiles by direct chunk writes, then every chunk read back against its checksum),
   :func:`racjax.maps.store.publish` (atomic rename to ``OUT``), journal removed, lock released.

A full disk (at any write, HDF5's included) stops the job with one :class:`MapDiskFullError`
line saying about how much more space it needs; only the journal's finished tiles are kept.
The design, its guarantees and the file format are in docs/maps.md.

Tests and tools inject behaviour through :class:`Hooks` (an argument, never the environment).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..batch.grid import GridResult
from ..model.robot import Robot
from ..util.files import check_replaceable
from ..util.progress import Progress
from .job import DEFAULT_STARTS, MapJob, differences, format_bytes, free_bytes, plan_map
from .mapfile import (
    MapConflictError,
    MapFileError,
    read_fingerprint,
)
from .readers import verify_complete_map
from .spec import GridSpec, tile_size
from .store import (
    ASSEMBLY,
    TILE_NAME,
    TILES_DIR,
    Assembler,
    IOEvent,
    IOHook,
    JobLock,
    Journal,
    inspect_partial,
    is_disk_full,
    publish,
    remove_journal,
    remove_partial,
)
from .tiles import InProcessTiles, TileFetch, TileSource


class MapDiskFullError(MapFileError):
    """The disk filled up during the job (finished tiles are kept for a resume)."""


@dataclass(frozen=True)
class Hooks:
    """Injection points of a job (tests, tools); all None in normal use.

    io: called before every journal write, fsync, rename and directory fsync, every tile of the
        assembly and the final rename (:class:`racjax.maps.store.IOEvent`); it may raise or
        end the process (fault injection).
    tile: ``tile(count, k)`` before tile k is computed, ``count`` tiles having been computed in
        this run (raise KeyboardInterrupt there to stop a job at a chosen point).
    kernel: a ``measure_on_grid``-compatible function evaluating the tiles instead of the
        fused kernel (e.g. a cheap stub).
    """

    io: IOHook | None = None
    tile: Callable[[int, int], None] | None = None
    kernel: Callable[..., GridResult] | None = None


class MapReport(NamedTuple):
    """What :func:`map_workspace` did: chunks computed now / already on disk, evaluations."""

    path: str
    chunks_total: int
    chunks_computed: int
    chunks_reused: int
    evaluations: int
    seconds: float
    message: str


def map_workspace(
    robot: Robot,
    grid: GridSpec,
    out: str | os.PathLike,
    *,
    store_all: bool = False,
    chunk: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    command: str = "",
    log: Callable[[str], None] | None = None,
    refine: bool = False,
    limits=None,
    resolver: str = "arm-angle",
    starts: int = DEFAULT_STARTS,
    objective: str = "lexicographic",
    hooks: Hooks | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
) -> MapReport:
    """Evaluate the RAC measure over ``grid`` and write (or resume) the HDF5 map ``out``.

    Args:
        robot: a model with an arm-angle IK (float64 for maps meant to be compared).
        grid: tips and number of arm angles.
        out: the map file; the job keeps its journal in ``out + ".partial"`` (a directory)
            and its lock in ``out + ".lock"`` until the map is complete.
        store_all: also store ``measure`` (x, y, z, arm_angle, mode).
        chunk: tips per chunk (default: about 524288 / K on the fast route, 131072 / K
            otherwise; at least 1).
        overwrite: replace an existing map or unfinished job of another grid/robot.
        progress: a progress bar on stderr (:class:`racjax.util.progress.Progress`:
            evaluations, rate, ETA) and the job's size estimate.
        command: the command line, stored as the ``command`` attribute.
        log: where notes go (default: stderr).
        refine: best / worst refined by :func:`racjax.best_arm_angle` (Newton on psi, not the
            nearest of the K angles), plus ``second_arm_angle`` / ``second_measure`` /
            ``ambiguous``; with ``limits`` (None, "urdf", "human" or (lower, upper); refused
            without ``refine``) also ``best_within_limits`` and ``best_feasible_arm_angle`` /
            ``_measure``.
        resolver: "arm-angle" (the K-angle sweep above) or "projected-gradient":
            :func:`racjax.resolve_redundancy` per tip from ``starts`` seeded random starts
            (any redundant chain, no arm-angle IK needed; ``grid.num_angles`` is ignored, there
            is no arm_angle coordinate; fields :class:`racjax.maps.mapfile.ProjectedSummary`;
            not with ``store_all``, ``refine`` or ``limits``; default chunk
            :data:`racjax.maps.job.PROJECTED_CHUNK`).
        objective: mode priority for m > 1 (:mod:`racjax.rac.objectives`: "lexicographic",
            the default, lowest frequency first; "weighted"; "min") of the refined or
            projected-gradient best and worst (then ``best_measure`` / ``worst_measure`` hold
            that objective); part of the job fingerprint. The plain sweep keeps the mode-0
            best (ValueError otherwise).
        hooks: test and tool injection points (:class:`Hooks`).
        workers: compute the tiles on a new local Dask cluster of this many single-threaded
            worker processes (:mod:`racjax.maps.distributed`; needs ``racjax[distributed]``),
            closed when the job ends. This process stays the only writer of the files, and the
            map is bitwise identical to a one-process map.
        scheduler: ... on the existing Dask cluster of this scheduler (``tcp://HOST:PORT``).
        client: ... on this ``distributed.Client`` (left open). At most one of the three.

    Raises:
        MapFileError: ``out`` or its journal holds a different job (and not ``overwrite``),
            ``out`` exists and is not a readable racjax map, the job cannot fit in the free
            disk space (:class:`MapDiskFullError` when the disk fills up while it runs), or
            another job holds ``out`` (:class:`racjax.maps.mapfile.MapInUseError`), or
            ``out.lock`` / ``out.partial`` is something racjax did not make (a link, a foreign
            file or folder; never written or deleted).
        racjax.util.files.OutputRefusedError: ``out`` is a link, a FIFO or a device (never
            replaced), or became one, or a foreign file, while the job ran.
        ValueError: bad options, no arm-angle IK, absurd grid, bad output path, or no tip of
            the grid within the arm's reach (:func:`racjax.maps.job.plan_map`); more than one
            of workers / scheduler / client, or workers < 1.
        racjax.maps.distributed.DistributedUnavailable: workers / scheduler without dask.
        racjax.maps.distributed.ClusterStartError: the local cluster of ``workers`` did not
            start, twice.
    """
    hooks = hooks or Hooks()
    _check_distribution(workers, scheduler, client)
    job = plan_map(
        robot,
        grid,
        out,
        store_all=store_all,
        chunk=chunk,
        command=command,
        refine=refine,
        limits=limits,
        resolver=resolver,
        starts=starts,
        objective=objective,
        custom_kernel=hooks.kernel is not None,
    )
    return _run_job(job, overwrite, progress, log, hooks, workers, scheduler, client)


def run_job(
    job: MapJob,
    *,
    overwrite: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    hooks: Hooks | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
) -> MapReport:
    """Run (or resume) a planned job; see the module docstring for the steps and
    :func:`map_workspace` for the errors and the Dask options."""
    _check_distribution(workers, scheduler, client)
    return _run_job(job, overwrite, progress, log, hooks, workers, scheduler, client)


def _run_job(
    job: MapJob,
    overwrite: bool,
    progress: bool,
    log: Callable[[str], None] | None,
    hooks: Hooks | None,
    workers: int | None,
    scheduler: str | None,
    client: Any,
) -> MapReport:
    """:func:`run_job` once the Dask options are checked (:func:`_check_distribution`, by
    :func:`run_job` or :func:`map_workspace`: once per job)."""
    hooks = hooks or Hooks()
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out, partial = job.out, job.partial
    check_replaceable(out, overwrite=True)  # a link, FIFO or device at out: never, overwrite or not
    if os.path.exists(out) and not overwrite:
        fp, old, complete = read_fingerprint(out)
        if fp == job.fingerprint and complete:
            verify_complete_map(out)  # MapConflictError (overwrite recomputes it) if damaged
            _remove_stale_journal(job)
            return MapReport(
                out, 0, 0, 0, 0, 0.0, f"{out} already holds this complete map; nothing to do"
            )
        raise MapConflictError(
            f"{out} exists and holds a different map (differs in: "
            f"{differences(old, job.description)})"
        )
    free = free_bytes(out)
    if progress:
        log(job.summary_text(free))
    need = _space_to_finish(job)
    if free is not None and need > free:
        raise MapFileError(
            f"{out}: the job needs about {need / 1e9:.3g} GB on disk (journal and final "
            f"file), {free / 1e9:.3g} GB are free; free space, choose another output "
            "directory, or map a smaller grid"
        )
    t0 = time.perf_counter()
    journal = None
    try:
        with JobLock(out):
            journal, done = _open_journal(job, overwrite, log, hooks.io)
            job = job.with_tile(tuple(journal.meta["tile"]))
            slices = job.slices
            todo = [k for k in range(len(slices)) if not done[k]]
            with Assembler(journal) as assembler:
                assembler.catch_up(done)
                if todo:
                    with _tile_source(job, hooks, workers, scheduler, client) as source:
                        _run_tiles(job, journal, assembler, todo, progress, source)
                publish(
                    assembler.finish(),
                    out,
                    hooks.io,
                    overwrite=overwrite,
                    ours=lambda path: _is_map_of(path, job),
                )
            if hooks.io is not None:
                hooks.io(IOEvent("remove-journal", partial))
            remove_journal(partial)
    except Exception as exc:
        if not is_disk_full(exc):
            raise
        raise MapDiskFullError(_disk_full_message(job, journal)) from None
    seconds = time.perf_counter() - t0
    evals = sum(tile_size(slices[k]) for k in todo) * job.per_tip
    reused = len(slices) - len(todo)
    return MapReport(
        out,
        len(slices),
        len(todo),
        reused,
        evals,
        seconds,
        f"wrote {out}: {len(todo)} chunks computed ({evals} evaluations in "
        f"{seconds:.1f} s, JIT compilation included{_where(workers, scheduler, client)}), "
        f"{reused} resumed from disk",
    )


def _is_map_of(path: str, job: MapJob) -> bool:
    """True if ``path`` is a racjax map of this job (one that publishing may replace)."""
    try:
        return read_fingerprint(path)[0] == job.fingerprint
    except MapFileError:
        return False


def _journal_held(job: MapJob) -> tuple[float, int]:
    """(fraction of the tiles this job's journal holds, bytes of its assembled file): what a
    resume does not write again and the space it gets back (the assembly restarts). Tile files
    are counted by name, not verified; (0, 0) unless ``OUT.partial`` is this job's journal."""
    try:
        state = inspect_partial(job.partial)
        if state.journal is None or state.journal.fingerprint != job.fingerprint:
            return 0.0, 0
        journal = state.journal
        names = os.listdir(journal.path)
        tiles_held = sum(
            1
            for name in os.listdir(os.path.join(journal.path, TILES_DIR))
            if (m := TILE_NAME.fullmatch(name))
            and m.group(2) is None
            and int(m.group(1)) < len(journal.slices)
        )
        assembly = (
            os.lstat(os.path.join(journal.path, ASSEMBLY)).st_size if ASSEMBLY in names else 0
        )
        return tiles_held / len(journal.slices), assembly
    except (MapFileError, OSError):
        return 0.0, 0


def _space_to_finish(job: MapJob) -> int:
    """Bytes the job still needs on disk, an upper bound (:meth:`MapJob.bytes_to_finish`),
    crediting what its journal already holds."""
    held, reclaimed = _journal_held(job)
    return job.bytes_to_finish(held) - reclaimed


def _disk_full_message(job: MapJob, journal: Journal | None) -> str:
    """The one line of :class:`MapDiskFullError`: how much more space the job needs, what is
    kept."""
    out, partial = job.out, job.partial
    kept = ""
    if journal is not None:
        with contextlib.suppress(OSError, MapFileError):
            kept = (
                f"; {int(journal.scan(repair=False)[0].sum())} of {len(journal.slices)} "
                f"chunks are kept in {partial}"
            )
    more = ""
    free = free_bytes(out)
    if free is not None:
        short = _space_to_finish(job) - free
        if short > 0:
            more = f" (about {format_bytes(short)} more are needed to finish)"
    return (
        f"{out}: no space left on the device{more}{kept}: free space and run the same job "
        "again to resume"
    )


def _check_distribution(workers: int | None, scheduler: str | None, client: Any) -> None:
    """Before anything is touched: at most one of workers / scheduler / client, workers >= 1,
    and dask installed when one is given."""
    options = {"workers": workers, "scheduler": scheduler, "client": client}
    given = [name for name, value in options.items() if value is not None]
    if len(given) > 1:
        raise ValueError(f"{' and '.join(given)}: give at most one of them")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise ValueError(f"workers = {workers!r}: need an integer >= 1")
    if workers is not None or scheduler is not None:
        from .distributed import require_distributed

        require_distributed()


def _where(workers: int | None, scheduler: str | None, client: Any) -> str:
    if workers is not None:
        return f", on {workers} local Dask worker{'s' if workers > 1 else ''}"
    if scheduler is not None:
        return f", on the Dask cluster at {scheduler}"
    return ", on a Dask cluster" if client is not None else ""


@contextlib.contextmanager
def _tile_source(
    job: MapJob, hooks: Hooks, workers: int | None, scheduler: str | None, client: Any
) -> Iterator[TileSource]:
    """This process (:class:`InProcessTiles`) or Dask workers (:mod:`racjax.maps.distributed`,
    imported only then; a local cluster is closed on the way out, Ctrl-C included)."""
    with contextlib.ExitStack() as stack:
        source: TileSource
        if workers is None and scheduler is None and client is None:
            source = InProcessTiles(job, hooks.kernel, hooks.tile)
        else:
            from . import distributed

            dask_client = stack.enter_context(distributed.cluster(workers, scheduler, client))
            source = distributed.DaskTiles(dask_client, job, hooks.kernel, hooks.tile)
        stack.callback(source.close)
        yield source


def _remove_stale_journal(job: MapJob) -> None:
    """After "nothing to do": the journal of this job left by a kill after the final rename
    (or racjax's debris of a journal) is removed, if no job holds the lock; anything else at
    ``OUT.partial`` is left as it is."""
    if not os.path.lexists(job.partial):
        return
    try:
        with JobLock(job.out):
            state = inspect_partial(job.partial)
            if state.kind == "debris" or (
                state.journal is not None and state.journal.fingerprint == job.fingerprint
            ):
                remove_partial(job.partial)
    except (MapFileError, OSError):  # busy, or not ours to remove: leave it
        pass


def _open_journal(
    job: MapJob, overwrite: bool, log: Callable[[str], None], hook: IOHook | None
) -> tuple[Journal, np.ndarray]:
    """(journal, done mask): this job's journal resumed, or a new one created exclusively.
    Called with the lock held, so nothing here races another racjax job.

    What else is at ``OUT.partial`` (:func:`racjax.maps.store.inspect_partial`): racjax's
    debris of a journal (its creation interrupted) is removed; a journal of another job or
    journal version, a damaged journal (job.json racjax began but cannot read), or a regular
    file is removed only with ``overwrite``
    (MapConflictError otherwise); anything else (a link, a folder that is not a racjax journal,
    a journal holding other files) is refused, ``overwrite`` or not (MapFileError), and nothing
    is deleted."""
    path = job.partial
    state = inspect_partial(path, hook)
    if state.kind == "journal" and state.journal is not None:
        journal = state.journal
        if journal.fingerprint == job.fingerprint:
            done, notes = journal.scan()
            for note in notes:
                log(f"racjax: {note}; recomputing it")
            if tuple(journal.meta["tile"]) != job.tile:
                log(
                    f"racjax: resuming with the file's chunk shape "
                    f"{tuple(journal.meta['tile'])} (not {job.tile} from the chunk size)"
                )
            return journal, done
        if not overwrite:
            raise MapConflictError(
                f"{path} holds an unfinished different job (differs in: "
                f"{differences(journal.meta['description'], job.description)})"
            )
    elif state.kind == "other-version" and not overwrite:
        version = (state.meta or {}).get("journal_version")
        raise MapConflictError(
            f"{path} holds an unfinished job made by another version of racjax (journal "
            f"version {version!r}), which this version does not resume"
        )
    elif state.kind == "damaged" and not overwrite:
        raise MapConflictError(f"{path} is a damaged racjax job journal ({state.reason})")
    elif state.kind == "file" and not overwrite:
        raise MapConflictError(f"{path} exists and is a regular file, not a racjax job journal")
    if state.kind != "absent":
        remove_partial(path)
    meta = {
        "fingerprint": job.fingerprint,
        "description": job.description,
        "layout": job.layout.as_dict(),
        "tile": list(job.tile),
    }
    journal = Journal.create(path, meta, hook)
    return journal, np.zeros(len(job.slices), bool)


def _run_tiles(
    job: MapJob,
    journal: Journal,
    assembler: Assembler,
    todo: list[int],
    progress: bool,
    source: TileSource,
) -> None:
    """Compute the tiles ``todo`` (``source``), commit each to the journal and add it to the
    final file, in the order they arrive.

    A writer thread fetches and commits tile k while the source computes the next ones (XLA,
    Dask's communication and file I/O release the GIL); one tile waits for the writer at most.
    One writer keeps the commits serial; leaving the ``with`` waits for it, so an interrupt
    never abandons a tile half committed (a kill can, and the journal's atomic rename covers
    it).
    """
    slices = job.slices
    pending_tiles = set(todo)
    done_evals = sum(tile_size(sl) for k, sl in enumerate(slices) if k not in pending_tiles)
    with (
        Progress(
            job.grid.num_tips * job.per_tip,
            "racjax map",
            "eval",
            enabled=progress,
            initial=done_evals * job.per_tip,
        ) as bar,
        ThreadPoolExecutor(max_workers=1) as writer,
    ):
        pending: list = []  # the tile being committed: (future, evaluations)

        def wait_for_store() -> None:
            if pending:
                future, n = pending.pop()
                future.result()  # re-raises a failed commit
                bar.update(n)

        for k, fetch in source.run(todo):
            wait_for_store()
            pending.append(
                (
                    writer.submit(_store_tile, journal, assembler, k, fetch),
                    tile_size(slices[k]) * job.per_tip,
                )
            )
        wait_for_store()


def _store_tile(journal: Journal, assembler: Assembler, k: int, fetch: TileFetch) -> None:
    """Fetch tile k's file (encoded and compressed where it was computed), commit it to the
    journal, then copy its chunks into the final file."""
    assembler.add(journal.commit(k, fetch()))
