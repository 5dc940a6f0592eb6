"""Where a map job's tiles are computed: the tile-source abstraction of the runner.

:func:`racjax.maps.runner.run_job` takes ``(k, fetch)`` pairs from a :class:`TileSource` and
commits them; :class:`InProcessTiles` computes them in this process,
:class:`racjax.maps.distributed.DaskTiles` on Dask workers. Both evaluate a tile the same way:
:func:`tile_input` (its tips, padded to one shape), :func:`evaluator`, :func:`tile_arrays` (the
file's arrays of the tile), :func:`tile_bytes` (its tile file: the arrays as compressed HDF5
chunks with their checksums, :func:`racjax.maps.store.tile_file`), so the results are the same
bitwise wherever a tile runs, and the compression is done where the tile was computed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from typing import Protocol

import numpy as np

from ..batch.chunks import pad_rows
from .job import MapJob
from .spec import tile_tips
from .store import tile_file
from .summaries import Fetch, padded_tips, projected_tile_evaluator, tile_evaluator


def evaluator(job: MapJob, kernel: Callable | None = None) -> Callable[[np.ndarray], Fetch]:
    """The job's tile evaluator: ``evaluate(padded tips (P, 3)) -> fetch`` (projected gradient,
    the fused sweep, or the reference route for --refine and a custom ``kernel``)."""
    if job.resolver is not None:  # projected gradient
        return projected_tile_evaluator(job.robot, job.resolver)
    summarise = None
    if job.refine is not None:
        from . import refine as _refine  # lazy: imports the resolver, which compiles

        summarise = _refine.make_refine_summary(job.limits, job.objective)
    padded = padded_tips(math.prod(job.tile), job.chunk)
    return tile_evaluator(
        job.robot, job.grid.arm_angles(), padded, job.store_all, summarise, kernel
    )


def tile_input(job: MapJob, sl: tuple[slice, ...]) -> np.ndarray:
    """The kernel input of one tile: its tips (T, 3) padded to the job's P rows."""
    return pad_rows(tile_tips(job.grid, sl), padded_tips(math.prod(job.tile), job.chunk))


def tile_arrays(sl: tuple[slice, ...], fetch: Fetch) -> dict[str, np.ndarray]:
    """Tile ``sl``'s arrays in the file's shapes (tile shape + trailing dims) from an
    evaluator's ``fetch`` (P padded rows; the first T kept)."""
    shape = tuple(s.stop - s.start for s in sl)
    n = math.prod(shape)
    summary, measure = fetch()
    arrays = {
        name: np.asarray(values)[:n].reshape(shape + np.shape(values)[1:])
        for name, values in summary._asdict().items()
        if values is not None  # a field this job does not make
    }
    if measure is not None:
        arrays["measure"] = measure[:n].reshape(shape + measure.shape[1:])
    return arrays


def tile_bytes(
    job: MapJob, k: int, sl: tuple[slice, ...], fetch: Fetch, level: int | None = None
) -> bytes:
    """Tile k's file (:func:`racjax.maps.store.tile_file`: its arrays as the final file's
    compressed chunks, with checksums) from an evaluator's ``fetch``; ``level``: the deflate
    level (default :data:`racjax.maps.mapfile.GZIP_LEVEL`)."""
    arrays = tile_arrays(sl, fetch)
    return tile_file(k, job.fingerprint, job.layout, job.tile, arrays, level)


#: a tile's file, as :func:`tile_bytes` gives it (called in the writer thread)
TileFetch = Callable[[], bytes]


class TileSource(Protocol):
    """Where tiles are computed: ``run(todo)`` yields ``(k, fetch)`` for every tile of ``todo``
    (in any order); ``close()`` releases what it holds. :class:`InProcessTiles` or
    :class:`racjax.maps.distributed.DaskTiles`."""

    def run(self, todo: list[int]) -> Iterator[tuple[int, TileFetch]]: ...

    def close(self) -> None: ...


class InProcessTiles:
    """Tiles computed in this process, in order (``tile_hook(count, k)`` before tile k): the
    kernel of tile k + 1 is dispatched (asynchronously) before the writer thread fetches and
    encodes tile k (zlib and hashlib release the GIL), so they overlap."""

    def __init__(
        self,
        job: MapJob,
        kernel: Callable | None = None,
        tile_hook: Callable[[int, int], None] | None = None,
    ):
        self.job, self.tile_hook = job, tile_hook
        self.evaluate = evaluator(job, kernel)

    def run(self, todo: list[int]) -> Iterator[tuple[int, TileFetch]]:
        slices = self.job.slices
        for count, k in enumerate(todo):
            if self.tile_hook is not None:
                self.tile_hook(count, k)
            fetch = self.evaluate(tile_input(self.job, slices[k]))
            yield k, functools.partial(tile_bytes, self.job, k, slices[k], fetch)

    def close(self) -> None:
        pass
