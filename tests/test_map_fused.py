"""The mapper's fused route (kernel + best/worst reduction + IK in one XLA program) against the
reference route (``measure_on_grid`` then ``summarise_chunk`` on the host): bitwise equal."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from racjax.batch import grid
from racjax.batch.chunks import pad_rows
from racjax.maps import spec, summaries
from racjax.maps.mapfile import XYZ_VARIABLES
from racjax.maps.runner import Hooks, map_workspace
from racjax.maps.spec import Axis, GridSpec

GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
NAMES = XYZ_VARIABLES + ("measure",)


def _map(path, robot, hooks=None) -> dict:
    map_workspace(robot, GRID, path, store_all=True, chunk=4, progress=False, hooks=hooks)
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in NAMES}


@pytest.mark.slow
def test_fused_route_equals_reference_route(tmp_path, paper):
    fused = _map(tmp_path / "fused.h5", paper)
    calls = []

    def kernel(*args, **kw):  # an injected kernel selects the reference route
        calls.append(1)
        return grid.measure_on_grid(*args, **kw)

    reference = _map(tmp_path / "reference.h5", paper, Hooks(kernel=kernel))
    assert len(calls) == 6
    for k in NAMES:
        np.testing.assert_array_equal(fused[k], reference[k], err_msg=k)
    assert np.isfinite(fused["best_measure"]).sum() >= 10


def test_padded_tips():
    assert summaries.padded_tips(1280, 1310) == 1310  # large tiles: the fixed chunk
    assert summaries.padded_tips(1400, 1310) == 1400  # a resumed file's larger tile
    assert summaries.padded_tips(18, 21845) == 32  # small grids: next power of two
    assert summaries.padded_tips(1, 5) == 1
    a = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(pad_rows(a, 5), [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert pad_rows(a, 3) is a


def test_custom_summarise_gets_the_chunks_grid_result(paper):
    """A post-processing ``summarise`` (signature of summarise_chunk) sees the GridResult."""
    angles = GRID.arm_angles()
    tips = pad_rows(spec.tile_tips(GRID, spec.tiles(GRID.shape, (1, 2, 2))[0]), 4)
    seen = []

    def summarise(robot, tips, arm_angles, result):
        seen.append(result.measure.shape)
        return summaries.summarise_chunk(robot, tips, arm_angles, result)

    custom, _ = summaries.tile_evaluator(paper, angles, 4, False, summarise)(tips)()
    fused, _ = summaries.tile_evaluator(paper, angles, 4, False)(tips)()
    assert seen == [(4, 6, 1)]
    for a, b in zip(custom, fused):
        np.testing.assert_array_equal(a, b)
