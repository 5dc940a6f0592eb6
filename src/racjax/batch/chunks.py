"""Fixed-shape chunks of a batch: every jitted call gets the same leading size.

A batch of T rows is cut into chunks of B rows; the last chunk is padded by repeating its last
row, so one compilation serves every chunk (and every batch with the same B), and the padded
rows' results are dropped. Used by the grid evaluation, the resolver, the design gradients and
the map tiles.
"""

from __future__ import annotations

import numpy as np


def call_rows(rows: int, chunk: int | None = None) -> int:
    """Rows per jitted call for a batch of ``rows`` cut into chunks of ``chunk`` rows: the next
    power of two >= ``rows``, at most ``chunk`` (so that batches of many sizes share a few
    compilations; the padding costs at most a factor two on an already small batch), at least
    1; ``chunk`` None: no upper bound. (A batch of ``chunk`` rows or more: ``chunk``.)"""
    pow2 = 1 << max(0, (rows - 1).bit_length())
    return max(1, pow2 if chunk is None else min(chunk, pow2))


def pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    """``a`` (T, ...) padded to ``rows`` >= T rows by repeating its last row (so every kernel
    call has one shape: one compilation for all chunks, the last one included)."""
    a = np.asarray(a)
    extra = rows - a.shape[0]
    if extra < 0:
        raise ValueError(f"pad_rows: {a.shape[0]} rows do not fit in {rows}")
    return a if extra == 0 else np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])


def in_blocks(fn, arrays, block: int) -> list[np.ndarray]:
    """``fn`` over the rows of ``arrays`` (each (L, ...)) in blocks of ``block`` rows, the last
    padded by :func:`pad_rows`, so ``fn`` always sees one shape (one compilation whatever L).
    ``fn(*blocks)`` returns a tuple of arrays with leading axis ``block``; the result is each
    of them over all blocks, as NumPy (L, ...), the padded rows dropped. With L = 0, ``fn``
    runs once on a block of zeros (for the output shapes) and every result has 0 rows."""
    arrays = [np.asarray(a) for a in arrays]
    L = arrays[0].shape[0]
    n = max(1, -(-L // block)) * block
    if L == 0:
        padded = [np.zeros((n,) + a.shape[1:], a.dtype) for a in arrays]
    else:
        padded = [pad_rows(a, n) for a in arrays]
    outs = [fn(*(p[i : i + block] for p in padded)) for i in range(0, n, block)]
    return [np.concatenate([np.asarray(x) for x in z])[:L] for z in zip(*outs, strict=True)]
