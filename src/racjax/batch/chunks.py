"""Fixed-shape chunks of a batch: every jitted call gets the same leading size.

A batch of T rows is cut into chunks of B rows; the last chunk is padded by repeating its last
row, so one compilation serves every chunk (and every batch with the same B), and the padded
rows' results are dropped. Used by the grid evaluation, the resolver, the design gradients and
the map tiles.
"""

from __future__ import annotations

import numpy as np


def pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    """``a`` (T, ...) padded to ``rows`` >= T rows by repeating its last row (so every kernel
    call has one shape: one compilation for all chunks, the last one included)."""
    a = np.asarray(a)
    extra = rows - a.shape[0]
    if extra < 0:
        raise ValueError(f"pad_rows: {a.shape[0]} rows do not fit in {rows}")
    return a if extra == 0 else np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])
