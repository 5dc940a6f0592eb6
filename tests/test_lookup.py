"""racjax.LookupTable: HDF5 round trip, off-grid accuracy, seam, peak switch, jit/vmap, npz."""

from __future__ import annotations

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

import racjax
from racjax.design import objective_on_pairs, optimal_measure
from racjax.maps.lookup import (
    FLAG_OUTSIDE,
    FLAG_PEAK_SWITCH,
    FLAG_UNREACHABLE,
    LookupTable,
    query,
)
from racjax.maps.mapfile import MapFileError
from racjax.maps.runner import map_workspace
from racjax.maps.spec import GridSpec, parse_axis

# the tip grid of the mapped file: 3 x 3 x 3 nodes, 4 cm apart, around r_d = [0.2, 0.4, -0.2]
MAP_AXES = ("0.16:0.24:3", "0.36:0.44:3", "-0.24:-0.16:3")
MAP_ANGLES = 72


def wrap(x):
    return np.angle(np.exp(1j * np.asarray(x)))


@pytest.fixture(scope="module")
def mapped(tmp_path_factory, paper):
    """A real ``racjax map`` file (the mapper of racjax.maps.runner) and the table read from it."""
    path = tmp_path_factory.mktemp("lookup") / "map.h5"
    grid = GridSpec(*(parse_axis(a, n) for a, n in zip(MAP_AXES, "xyz")), MAP_ANGLES)
    map_workspace(paper, grid, path, progress=False, log=lambda msg: None)
    return path, LookupTable.from_hdf5(path)


@pytest.mark.slow
def test_hdf5_round_trip_at_nodes(mapped, paper):
    path, table = mapped
    with h5py.File(path, "r") as f:
        x, y, z = f["x"][...], f["y"][...], f["z"][...]
        psi_file, w_file = f["best_arm_angle"][...], f["best_measure"][...]
        q_file = f["best_joint_angles"][...]
    assert np.all(np.isfinite(w_file))
    # robot rebuilt from the file's URDF text and passive parameters
    for name, leaf in paper.numpy().items():
        np.testing.assert_array_equal(np.asarray(getattr(table.robot, name)), leaf)
    assert table.robot.arm_joints == paper.arm_joints
    nodes = np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1).reshape(-1, 3)
    res = table(nodes)
    assert np.all(np.asarray(res.valid)) and not np.any(np.asarray(res.flags))
    # exact: a query at a node returns the node's stored values (angle modulo 2 pi)
    np.testing.assert_array_equal(np.asarray(res.arm_angle), wrap(psi_file).reshape(-1))
    np.testing.assert_array_equal(np.asarray(res.measure), w_file.reshape(-1))
    np.testing.assert_allclose(np.asarray(res.q), q_file.reshape(-1, paper.num_joints), atol=1e-12)
    # and against fresh computations: the measure at the returned configuration is the stored
    # best measure; the stored best angle is the refined optimum to within the map's sampling
    w_fresh = jax.vmap(racjax.rac_measure, in_axes=(None, 0))(paper, res.q)[:, 0]
    np.testing.assert_allclose(np.asarray(w_fresh), w_file.reshape(-1), rtol=1e-9, atol=1e-16)
    opt = optimal_measure(paper, nodes, method="sweep")
    single = ~np.isfinite(opt.second_measure) | (opt.second_measure < opt.measure - 1e-3)
    assert single.sum() >= 20
    half_step = np.pi / MAP_ANGLES
    assert np.all(np.abs(wrap(opt.arm_angle - res.arm_angle))[single] <= half_step + 1e-9)
    assert np.all(opt.measure >= np.asarray(res.measure) - 1e-15)
    tips = np.asarray(jax.vmap(racjax.tip_position, in_axes=(None, 0))(paper, res.q))
    np.testing.assert_allclose(tips, nodes, atol=1e-12)


BOX = np.array([[0.12, 0.28], [0.28, 0.44], [-0.24, -0.08]])  # scripts/lookup_accuracy.py


@pytest.fixture(scope="module")
def refined_table(paper):
    """Refined optima at 4 cm spacing (5 x 5 x 5 nodes) over the box of the accuracy study."""
    axes = [np.linspace(lo, hi, 5) for lo, hi in BOX]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    opt = optimal_measure(paper, nodes, method="sweep")
    return LookupTable.from_arrays(
        paper,
        *axes,
        opt.arm_angle.reshape(5, 5, 5),
        opt.measure.reshape(5, 5, 5),
        second_arm_angle=opt.second_arm_angle.reshape(5, 5, 5),
        second_measure=opt.second_measure.reshape(5, 5, 5),
    )


@pytest.mark.slow
def test_off_grid_accuracy_within_reported_error(refined_table, paper):
    # README, "Lookup tables and design gradients", 4 cm row (over points not flagged as peak
    # switches): median / p95 |dpsi| 1.8e-3 / 1.0e-2 rad, p95 |dw| 3.0e-3 m/N, p95 loss
    # 3.2e-6 m/N. A sample of 60 points stays within 1.5 times those.
    rng = np.random.default_rng(7)
    tips = rng.uniform(BOX[:, 0], BOX[:, 1], (60, 3))
    res = refined_table(tips)
    opt = optimal_measure(paper, tips, method="sweep")
    assert np.all(np.asarray(res.valid))
    calm = (np.asarray(res.flags) & FLAG_PEAK_SWITCH) == 0
    assert calm.sum() >= 40
    dpsi = np.abs(wrap(np.asarray(res.arm_angle) - opt.arm_angle))[calm]
    dw = np.abs(np.asarray(res.measure) - opt.measure)[calm]
    assert np.median(dpsi) < 1.5 * 1.8e-3 and np.percentile(dpsi, 95) < 1.5 * 1.0e-2
    assert np.percentile(dw, 95) < 1.5 * 3.0e-3
    assert np.median(dpsi) > 1e-5  # interpolation error is real: not comparing a node with itself
    # the tip is exact whatever the angle error
    reached = jax.vmap(racjax.tip_position, in_axes=(None, 0))(paper, res.q)
    np.testing.assert_allclose(np.asarray(reached), tips, atol=1e-12)
    # using the table's angle costs a little robustness, never gains any
    loss = opt.measure - objective_on_pairs(paper, tips, res.arm_angle)
    assert np.all(loss >= -1e-15) and np.percentile(loss[calm], 95) < 1.5 * 3.2e-6
    # At the peak switches the second peaks help (README: median loss 1.0e-6 vs 1.4e-4 at
    # 4 cm): compared with the same table without them (the nearest corner's angle).
    plain = LookupTable.from_arrays(
        paper,
        np.asarray(refined_table.x),
        np.asarray(refined_table.y),
        np.asarray(refined_table.z),
        np.asarray(refined_table.best_arm_angle),
        np.asarray(refined_table.best_measure),
    )
    loss_plain = opt.measure - objective_on_pairs(paper, tips, plain(tips).arm_angle)
    flagged = ~calm
    assert flagged.sum() >= 5 and np.all(loss_plain[calm] == loss[calm])
    assert np.median(loss[flagged]) < 1e-5 < np.median(loss_plain[flagged])
    assert loss[flagged].max() < loss_plain[flagged].max()


def synthetic(paper, psi, w=None, reachable=None, threshold=np.pi / 2, second=None, second_w=None):
    """A 2 x 2 x 2 table over x [0.18, 0.22], y [0.38, 0.42], z [-0.22, -0.18] m."""
    psi = np.asarray(psi, float)
    w = -1e-3 * np.ones_like(psi) if w is None else np.asarray(w, float)
    axes = [np.array([0.18, 0.22]), np.array([0.38, 0.42]), np.array([-0.22, -0.18])]
    return LookupTable.from_arrays(
        paper, *axes, psi, w, reachable, threshold, second, second_w
    ), axes


def test_trilinear_matches_scipy_away_from_the_seam(paper):
    rng = np.random.default_rng(3)
    psi = 0.5 + 0.3 * rng.standard_normal((2, 2, 2))
    w = -1e-3 * rng.uniform(size=(2, 2, 2))
    table, axes = synthetic(paper, psi, w)
    tips = rng.uniform([0.18, 0.38, -0.22], [0.22, 0.42, -0.18], (25, 3))
    res = table(tips)
    expected = np.mod(RegularGridInterpolator(axes, psi)(tips), 2 * np.pi)  # [0, 2 pi)
    np.testing.assert_allclose(np.asarray(res.arm_angle), expected, rtol=0, atol=1e-13)
    np.testing.assert_allclose(
        np.asarray(res.measure), RegularGridInterpolator(axes, w)(tips), rtol=1e-12
    )


def test_seam_interpolates_the_short_way(paper):
    psi = np.empty((2, 2, 2))
    psi[0], psi[1] = np.pi - 0.1, -np.pi + 0.1  # 0.2 rad apart across the seam
    table, _ = synthetic(paper, psi)
    t = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    tips = np.stack([0.18 + 0.04 * t, np.full(5, 0.40), np.full(5, -0.20)], axis=1)
    res = table(tips)
    expected = np.pi - 0.1 + 0.2 * t  # unwrapped by hand
    assert not np.any(np.asarray(res.flags))
    np.testing.assert_allclose(wrap(np.asarray(res.arm_angle) - expected), 0, atol=1e-13)
    assert np.all(np.abs(np.asarray(res.arm_angle)) >= np.pi - 0.1 - 1e-12)  # never near 0
    # the joint angles are the IK at that angle: the arm angle of q is the returned angle
    back = jax.vmap(racjax.arm_angle_of, in_axes=(None, 0))(paper, res.q)
    np.testing.assert_allclose(wrap(np.asarray(back) - expected), 0, atol=1e-9)


def test_zero_two_pi_seam_interpolates_the_short_way(paper):
    """Corners at 2 pi - 0.1 and 0.1 (0.2 rad apart across the 0 / 2 pi seam of the reported
    convention): the interpolated angle goes through 0, stays in [0, 2 pi), is never near pi,
    and is bitwise the stored value at the nodes."""
    psi = np.empty((2, 2, 2))
    psi[0], psi[1] = 2 * np.pi - 0.1, 0.1
    table, _ = synthetic(paper, psi)
    t = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    tips = np.stack([0.18 + 0.04 * t, np.full(5, 0.40), np.full(5, -0.20)], axis=1)
    res = table(tips)
    got = np.asarray(res.arm_angle)
    assert not np.any(np.asarray(res.flags)) and np.all(np.asarray(res.valid))
    assert np.all((got >= 0) & (got < 2 * np.pi))
    expected = -0.1 + 0.2 * t  # unwrapped by hand: -0.1, -0.05, 0, 0.05, 0.1
    np.testing.assert_allclose(wrap(got - expected), 0, atol=1e-13)
    np.testing.assert_allclose(got[[0, 1, 3, 4]], np.mod(expected[[0, 1, 3, 4]], 2 * np.pi))
    assert got[2] < 1e-13 or got[2] > 2 * np.pi - 1e-13  # 0 on the circle, not pi
    assert got[0] == psi[0, 0, 0] and got[4] == psi[1, 0, 0]  # nodes: bit for bit


def test_peak_switch_uses_the_nearest_cell_and_flags(paper):
    psi = np.empty((2, 2, 2))
    psi[0], psi[1] = 1.0, -2.0  # 3 rad apart: different peaks
    w = np.empty((2, 2, 2))
    w[0], w[1] = -1e-3, -3e-3
    table, _ = synthetic(paper, psi, w)
    tips = np.array([[0.18 + 0.04 * t, 0.41, -0.19] for t in (0.3, 0.7, 0.0)])
    res = table(tips)
    flags = np.asarray(res.flags)
    assert flags[0] == FLAG_PEAK_SWITCH and flags[1] == FLAG_PEAK_SWITCH
    assert flags[2] == 0  # at the face x = x0 the other peak's cells take no part
    np.testing.assert_array_equal(np.asarray(res.arm_angle), np.mod([1.0, -2.0, 1.0], 2 * np.pi))
    np.testing.assert_allclose(np.asarray(res.measure), [-1.6e-3, -2.4e-3, -1e-3], rtol=1e-12)
    assert np.all(np.asarray(res.valid))
    # a threshold above the 3 rad gap averages instead (circularly) and does not flag
    wide, _ = synthetic(paper, psi, w, threshold=np.pi)
    r2 = wide(tips[:1])
    assert int(r2.flags[0]) == 0
    np.testing.assert_allclose(
        float(r2.arm_angle[0]), np.mod(1.0 + 0.3 * wrap(-3.0), 2 * np.pi), atol=1e-13
    )


def test_peak_switch_follows_the_nearest_peak_with_second_peaks(paper):
    """With second-peak angles the switching corners contribute the nearest corner's peak:
    the angle is interpolated along that peak (still flagged); a corner without a near second
    peak falls back to the nearest corner's angle."""
    psi, second = np.empty((2, 2, 2)), np.empty((2, 2, 2))
    psi[0], second[0] = 1.0, -1.8  # x0 corners: best on peak A (1.0), second on peak B
    psi[1], second[1] = -2.0, 1.2  # x1 corners: best on peak B (-2.0), second on peak A
    table, _ = synthetic(paper, psi, second=second)
    tips = np.array([[0.18 + 0.04 * t, 0.41, -0.19] for t in (0.3, 0.7)])
    res = table(tips)
    assert np.all(np.asarray(res.flags) == FLAG_PEAK_SWITCH)
    np.testing.assert_allclose(
        np.asarray(res.arm_angle),
        np.mod([1.0 + 0.3 * (1.2 - 1.0), -2.0 + 0.3 * (-1.8 + 2.0)], 2 * np.pi),
        atol=1e-13,
    )
    # at the nodes the stored best comes back unchanged
    np.testing.assert_array_equal(
        np.asarray(table(np.array([[0.18, 0.38, -0.22], [0.22, 0.38, -0.22]])).arm_angle),
        np.mod([1.0, -2.0], 2 * np.pi),
    )
    # with the second peaks' measures the better interpolated peak is taken: at t = 0.3 peak
    # A (near x0) interpolates to 0.7 (-3e-3) + 0.3 (-6e-3), peak B to 0.7 (-3.5e-3) +
    # 0.3 (-1e-3), which is higher: B, interpolated from x0's second peak -1.8
    w, second_w = np.empty((2, 2, 2)), np.empty((2, 2, 2))
    w[0], second_w[0] = -3e-3, -3.5e-3
    w[1], second_w[1] = -1e-3, -6e-3
    both, _ = synthetic(paper, psi, w, second=second, second_w=second_w)
    r = both(tips)
    np.testing.assert_allclose(
        np.asarray(r.arm_angle),
        np.mod([-1.8 + 0.3 * (-2.0 + 1.8), -2.0 + 0.3 * (-1.8 + 2.0)], 2 * np.pi),
        atol=1e-13,
    )
    np.testing.assert_allclose(
        np.asarray(r.measure), [0.7 * -3e-3 + 0.3 * -1e-3, 0.3 * -3e-3 + 0.7 * -1e-3], rtol=1e-12
    )
    # one switching corner without a near second peak: peak A is incomplete; without second
    # measures peak B is not taken either: the nearest corner's angle
    second[1, 1, 1] = np.nan
    partial_table, _ = synthetic(paper, psi, second=second)
    r = partial_table(tips[:1])
    assert float(r.arm_angle[0]) == 1.0 and int(r.flags[0]) == FLAG_PEAK_SWITCH


def test_outside_clamp_and_unreachable(paper):
    table, _ = synthetic(paper, np.full((2, 2, 2), 0.4))
    out = np.array([[0.25, 0.40, -0.20]])
    res = table(out)
    assert int(res.flags[0]) == FLAG_OUTSIDE and not bool(res.valid[0])
    assert np.isnan(float(res.arm_angle[0])) and np.all(np.isnan(np.asarray(res.q)))
    res = table(out, clamp=True)
    assert int(res.flags[0]) == FLAG_OUTSIDE and bool(res.valid[0])
    assert float(res.arm_angle[0]) == pytest.approx(0.4, abs=1e-14)
    reached = racjax.tip_position(paper, res.q[0])
    np.testing.assert_allclose(np.asarray(reached), out[0], atol=1e-12)  # the true tip
    # an unreachable corner poisons its cell, not the opposite face
    reach = np.ones((2, 2, 2), bool)
    reach[1, 1, 1] = False
    table, _ = synthetic(paper, np.full((2, 2, 2), 0.4), reachable=reach)
    res = table(np.array([[0.21, 0.41, -0.19], [0.18, 0.41, -0.19]]))
    assert int(res.flags[0]) == FLAG_UNREACHABLE and np.isnan(float(res.measure[0]))
    assert int(res.flags[1]) == 0 and bool(res.valid[1])
    # a tip beyond the arm's reach inside the grid box
    far = LookupTable.from_arrays(
        paper, [0.2, 0.3], [0.5, 0.7], [-0.2, 0.0], np.zeros((2, 2, 2)), np.zeros((2, 2, 2))
    )
    assert int(far(np.array([0.3, 0.7, 0.0])).flags) == FLAG_UNREACHABLE


@pytest.mark.slow
def test_jit_vmap_and_loop_agree(refined_table):
    rng = np.random.default_rng(11)
    tips = jnp.asarray(rng.uniform(BOX[:, 0] - 0.01, BOX[:, 1] + 0.01, (12, 3)))
    batched = jax.jit(jax.vmap(query, in_axes=(None, 0)))(refined_table, tips)
    for k in range(2):  # eager, un-jitted single queries
        one = query(refined_table, tips[k])
        for a, b in zip(one, batched):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[k], rtol=1e-13, atol=1e-15)
    direct = refined_table(tips)
    for a, b in zip(direct, batched):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_hdf5_second_peaks_are_read_when_the_map_has_them(mapped, tmp_path, paper):
    """A ``racjax map --refine`` file has ``second_arm_angle`` in [0, 2 pi) and
    ``second_measure``: read as stored; a map without them gives NaN."""
    _, table = mapped
    assert np.all(np.isnan(np.asarray(table.second_arm_angle)))
    path = tmp_path / "refined.h5"
    grid = GridSpec(*(parse_axis(a, n) for a, n in zip(MAP_AXES, "xyz")), 12)
    map_workspace(paper, grid, path, progress=False, log=lambda msg: None, refine=True)
    back = LookupTable.from_hdf5(path)
    with h5py.File(path, "r") as f:
        stored = {n: f[n][...] for n in ("second_arm_angle", "second_measure")}
    assert np.isfinite(stored["second_arm_angle"]).any()  # the test can see a second peak
    np.testing.assert_array_equal(np.asarray(back.second_arm_angle), stored["second_arm_angle"])
    np.testing.assert_array_equal(np.asarray(back.second_measure), stored["second_measure"])


def test_npz_round_trip(refined_table, tmp_path):
    path = tmp_path / "table.npz"
    refined_table.to_npz(path)
    with np.load(path, allow_pickle=False) as raw:  # readable by NumPy alone, no pickle
        assert str(raw["format"]) == "racjax-lookup" and int(raw["version"]) == 1
        assert raw["reachable"].dtype == np.uint8 and raw["best_measure"].shape == (5, 5, 5)
        np.testing.assert_array_equal(raw["x"], np.asarray(refined_table.x))
    back = LookupTable.from_npz(path)
    assert np.isfinite(np.asarray(back.second_arm_angle)).sum() >= 20
    for name in (
        "x",
        "y",
        "z",
        "best_arm_angle",
        "best_measure",
        "reachable",
        "second_arm_angle",
        "second_measure",
    ):
        np.testing.assert_array_equal(
            np.asarray(getattr(back, name)), np.asarray(getattr(refined_table, name))
        )
    tips = np.array([[0.203, 0.411, -0.197], [0.5, 0.5, 0.5], [0.15, 0.3, -0.1]])
    for a, b in zip(back(tips), refined_table(tips)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_input(paper, tmp_path):
    psi = np.zeros((2, 2, 2))
    with pytest.raises(ValueError, match="strictly increasing"):
        LookupTable.from_arrays(paper, [0.2, 0.1], [0, 1], [0, 1], psi, psi)
    with pytest.raises(ValueError, match="best_measure"):
        LookupTable.from_arrays(paper, [0, 1], [0, 1], [0, 1], psi, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="switch_threshold"):
        LookupTable.from_arrays(paper, [0, 1], [0, 1], [0, 1], psi, psi, switch_threshold=0)
    with pytest.raises(ValueError, match=r"tips must have shape"):
        synthetic(paper, psi)[0](np.zeros((2, 2)))
    bogus = tmp_path / "bogus.h5"
    with h5py.File(bogus, "w") as f:
        f["x"] = np.zeros(2)
    with pytest.raises(MapFileError, match="not a racjax map"):
        LookupTable.from_hdf5(bogus)
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(MapFileError, match="cannot read"):
        LookupTable.from_npz(tmp_path / "text.npz")
