"""``racjax map`` / ``map_workspace`` on a general four-joint arm (TALOS's left arm: no spherical
shoulder, two passive torso joints, the wrist locked): the general route of
:mod:`racjax.batch.general` chosen automatically.

Quick tier: the plan (default grid from the sampled reach, the job identity, the extra
``best_branch`` variable) with nothing compiled; the reach checked against Pinocchio's forward
kinematics.
Slow tier: a 3 x 3 x 2 x 8 map through the CLI, the stored best measure at the stored q
recomputed by the Pinocchio + literal state-space oracle, the stored q reaching the tip and
having the stored arm angle (Pinocchio placements), the stored best no worse than a sweep of
every branch separately, and a LookupTable of the map (q at the nodes, off-grid q reaching the
query tip at the interpolated arm angle, NPZ/HDF5 round trips).
"""

import json

import numpy as np
import pytest
from test_general_arm import (
    ROBOTS,
    TALOS_FILE,
    TALOS_LOCKED,
    TALOS_PASSIVE,
    TALOS_TIP,
    literal_arm_angle,
    needs_data,
    talos,
    talos_pin,
    tip_of,
)

from racjax.batch import general as bg
from racjax.maps import spec
from racjax.maps.job import plan_map

pytestmark = needs_data
xr = pytest.importorskip("xarray")

#: a reachable tip of TALOS's left arm (its active joints)
Q_CENTRE = np.array([0.3, 0.5, -0.4, -0.9])


def test_default_grid_covers_the_reach_by_pinocchio(tmp_path):
    robot = talos()
    ref = talos_pin(robot)
    pin = ref.pin
    rest = np.asarray(robot.rest_configuration())
    pin.forwardKinematics(ref.model, ref.data, ref.q(rest))
    first = robot.joint_names[robot.active_index[0]]
    s = ref.data.oMi[ref.model.getJointId(first)].translation.copy()
    rng = np.random.default_rng(0)
    far = 0.0
    for _ in range(300):
        q = rest.copy()
        q[list(robot.active_index)] = rng.uniform(-np.pi, np.pi, 4)
        tip, _, _ = ref.tip_M_J(q)
        far = max(far, float(np.linalg.norm(tip - s)))
    reach = spec.general_reach(robot)
    assert far <= reach <= 1.5 * far  # an upper bound, not a wild one
    g = spec.default_grid(robot, points=5, num_angles=8)
    # the sampled box (tests/test_robot_report.py checks it in detail): inside the old cube
    # of half-width general_reach widened by the margin, and the shell about s
    margin = spec.REACH_MARGIN * reach + 1e-3
    for axis, c in zip((g.x, g.y, g.z), s):
        assert c - reach - margin <= axis.start < axis.stop <= c + reach + margin
        assert axis.num == 5
    shell_s, _, r_out = spec.reach_shell(robot)
    np.testing.assert_allclose(shell_s, s, atol=1e-12)
    assert far < r_out <= reach * (1 + spec.REACH_MARGIN) + 1e-12
    assert spec.arm_angle_ik_problem(robot) is None
    assert 0 < spec.count_geometrically_reachable(robot, g) < g.num_tips
    job = plan_map(robot, g, tmp_path / "talos.h5")
    assert job.route == "general"
    general = job.description["general_arm"]
    assert general["active_joints"] == [f"arm_left_{k}_joint" for k in (1, 2, 3, 4)]
    assert general["elbow_joint"] == "arm_left_4_joint"
    assert job.layout.variables["best_branch"]["dims"] == ["x", "y", "z"]
    # another elbow point is another arm angle: another job
    other = plan_map(talos(elbow="arm_left_3_joint"), g, tmp_path / "talos.h5")
    assert other.fingerprint != job.fingerprint


def test_chunk_rules_are_the_ones_help_and_docs_state(tmp_path, paper):
    """The default chunk of each route, as plan_map picks it, and as map --help and
    docs/mapping.md state it (a general arm's is small: 4096 evaluations)."""
    from pathlib import Path

    from racjax.batch import grid as bgrid
    from racjax.cli.main import build_parser
    from racjax.maps import job as mj

    g = spec.default_grid(talos(), points=5, num_angles=8)
    assert plan_map(talos(), g, tmp_path / "t.h5").chunk == bgrid.MAP_GENERAL_CHUNK_EVALUATIONS // 8
    fast = plan_map(paper, spec.default_grid(paper, points=5, num_angles=8), tmp_path / "p.h5")
    assert fast.route == "fast" and fast.chunk == bgrid.MAP_FAST_CHUNK_EVALUATIONS // 8
    generic = plan_map(
        paper,
        spec.default_grid(paper, points=5, num_angles=8),
        tmp_path / "p.h5",
        custom_kernel=True,
    )
    assert generic.chunk == bgrid.MAP_CHUNK_EVALUATIONS // 8
    projected = plan_map(talos(), g, tmp_path / "t.h5", resolver="projected-gradient")
    assert projected.chunk == mj.PROJECTED_CHUNK
    (map_parser,) = [
        a for a in build_parser()._subparsers._group_actions[0].choices.items() if a[0] == "map"
    ]
    chunk_help = " ".join(a.help for a in map_parser[1]._actions if "--chunk" in a.option_strings)
    docs = (Path(__file__).parents[1] / "docs" / "mapping.md").read_text()
    for value in (
        bgrid.MAP_FAST_CHUNK_EVALUATIONS,
        bgrid.MAP_CHUNK_EVALUATIONS,
        bgrid.MAP_GENERAL_CHUNK_EVALUATIONS,
    ):
        assert f"{value} / K" in chunk_help and f"{value} / K" in " ".join(docs.split())
    assert f"{mj.PROJECTED_CHUNK} with" in chunk_help


def test_no_general_arm_is_refused_with_the_reasons(tmp_path, arm7):
    problem = spec.arm_angle_ik_problem(arm7)
    assert "7 active joints" in problem and "no general four-joint arm" in problem
    with pytest.raises(ValueError, match="projected-gradient"):
        plan_map(arm7, spec.default_grid(talos(), points=2, num_angles=4), tmp_path / "a.h5")


def _cli_args(out, *extra):
    passive = [f"--passive={n}={k},{d}" for n, (k, d) in TALOS_PASSIVE.items()]
    lock = [f"--lock={n}={v}" for n, v in TALOS_LOCKED.items()]
    return [
        "map",
        "--robot",
        str(ROBOTS / TALOS_FILE),
        "--tip",
        TALOS_TIP,
        *passive,
        *lock,
        *extra,
        "--quiet",
        "--out",
        str(out),
    ]


@pytest.fixture(scope="module")
def talos_map_file(tmp_path_factory):
    """(robot, path) of a 3 x 3 x 2 tips x 8 angles map of TALOS's arm by the CLI."""
    from racjax.cli.main import main

    robot = talos()
    c = tip_of(robot, Q_CENTRE)
    axes = [
        f"--{a}={c[i] - 0.04:.6f}:{c[i] + 0.04:.6f}:{n}"
        for i, (a, n) in enumerate(zip("xyz", (3, 3, 2)))
    ]
    out = tmp_path_factory.mktemp("gmap") / "talos.h5"
    assert main(_cli_args(out, *axes, "--angles", "8", "--chunk", "6")) == 0
    return robot, out


@pytest.fixture(scope="module")
def talos_map(talos_map_file):
    robot, out = talos_map_file
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        return robot, ds.load()


@pytest.mark.slow
def test_map_best_confirmed_by_the_oracle(talos_map, oracle):
    from test_general_arm_oracle import oracle_w

    robot, ds = talos_map
    ref = talos_pin(robot)
    job = json.loads(ds.attrs["job"])
    assert job["general_arm"]["route"] == "general"
    ok = ds.reachable.values.astype(bool)
    assert ok.sum() >= 12  # most of the small box around a reachable tip
    tips = np.stack(np.meshgrid(ds.x, ds.y, ds.z, indexing="ij"), axis=-1)
    branch = ds.best_branch.values
    assert np.all(np.isnan(branch[~ok])) and np.all(np.isin(branch[ok], range(bg.MAX_BRANCHES)))
    for idx in zip(*np.nonzero(ok)):
        q = ds.best_joint_angles.values[idx]
        tip = tips[idx]
        w_ref = oracle_w(robot, ref, oracle, q)
        np.testing.assert_allclose(ds.best_measure.values[idx], w_ref[0], rtol=1e-8, atol=1e-12)
        _, M, J = ref.tip_M_J(np.asarray(q))  # frequencies: the literal state space's poles
        kp, kv = np.asarray(robot.stiffness), np.asarray(robot.damping)
        om_ref = oracle.literal_modes(M, J, list(robot.passive_index), kp, kv)[0]
        np.testing.assert_allclose(ds.best_natural_frequency.values[idx], om_ref, rtol=1e-8)
        psi_ref, tip_ref = literal_arm_angle(ref, robot, q, "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, tip, atol=1e-9)
        assert abs(np.angle(np.exp(1j * (psi_ref - ds.best_arm_angle.values[idx])))) < 1e-8
        rest = np.asarray(robot.rest_configuration())
        passive = list(robot.passive_index)
        np.testing.assert_array_equal(q[passive], rest[passive])
        assert ds.worst_measure.values[idx] <= ds.best_measure.values[idx]


@pytest.mark.slow
def test_map_best_is_the_best_over_every_branch_and_angle(talos_map):
    """At the map's 8 arm angles, every branch measured separately (evaluate_branches, checked
    against the oracle in test_general_arm_oracle): the stored best is their maximum."""
    import jax
    import jax.numpy as jnp

    robot, ds = talos_map
    tips = np.stack(np.meshgrid(ds.x, ds.y, ds.z, indexing="ij"), axis=-1).reshape(-1, 3)
    tables = bg.tables(robot, jnp.asarray(tips))
    psi = jnp.asarray(ds.arm_angle.values)
    ev = jax.vmap(lambda tb: jax.vmap(lambda p: bg.evaluate_branches(robot, tb, p))(psi))(tables)
    w = np.asarray(ev.measure[..., 0]).reshape(len(tips), -1)
    best = np.where(np.isnan(w), -np.inf, w).max(axis=1)
    stored = ds.best_measure.values.reshape(-1)
    ok = np.isfinite(best)
    np.testing.assert_array_equal(ok, ds.reachable.values.reshape(-1).astype(bool))
    np.testing.assert_allclose(stored[ok], best[ok], rtol=1e-12)


@pytest.mark.slow
def test_refined_map_of_a_general_arm(tmp_path, oracle, talos_map):
    """--refine --limits urdf on two tips: best_arm_angle's refined best (branch stored), no
    worse than the sweep's best at the same tips, confirmed by the oracle at the stored q."""
    from test_general_arm_oracle import oracle_w

    from racjax.cli.main import main

    robot, sweep = talos_map
    ref = talos_pin(robot)
    x, y = float(sweep.x[1]), float(sweep.y[1])
    z = [float(v) for v in sweep.z.values]
    out = tmp_path / "refined.h5"
    axes = [f"--x={x!r}", f"--y={y!r}", f"--z={z[0]!r}:{z[1]!r}:2"]
    assert main(_cli_args(out, *axes, "--angles", "8", "--refine", "--limits", "urdf")) == 0
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        ds = ds.load()
    assert "best_branch" in ds and "best_feasible_measure" in ds
    best = sweep.best_measure.sel(x=x, y=y).values
    ok = ds.reachable.values[0, 0].astype(bool)
    np.testing.assert_array_equal(ok, np.isfinite(best))
    for k in np.nonzero(ok)[0]:
        q = ds.best_joint_angles.values[0, 0, k]
        w = ds.best_measure.values[0, 0, k]
        assert w >= best[k] - 1e-12  # refined: at least the sweep's best
        np.testing.assert_allclose(w, oracle_w(robot, ref, oracle, q)[0], rtol=1e-8, atol=1e-12)
        _, tip_ref = literal_arm_angle(ref, robot, q, "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, [x, y, z[k]], atol=1e-9)
        assert ds.best_branch.values[0, 0, k] in range(bg.MAX_BRANCHES)


def test_lookup_table_of_a_general_arm_needs_the_maps_joint_angles():
    from racjax.maps.lookup import LookupTable

    robot = talos()
    axes = [np.array([0.0, 0.1])] * 3
    psi = np.zeros((2, 2, 2))
    with pytest.raises(ValueError, match=r"general four-joint arm .* needs the map's best_joint"):
        LookupTable.from_arrays(robot, *axes, psi, psi)
    with pytest.raises(ValueError, match=r"best_joint_angles: shape \(2, 2, 2, 3\)"):
        LookupTable.from_arrays(robot, *axes, psi, psi, best_joint_angles=np.zeros((2, 2, 2, 3)))
    q = np.zeros((2, 2, 2, robot.num_joints))
    q[0, 0, 0, 0] = np.nan  # a node without joint angles is unreachable
    table = LookupTable.from_arrays(robot, *axes, psi, psi, best_joint_angles=q)
    assert table.general and int(np.asarray(table.reachable).sum()) == 7
    np.testing.assert_array_equal(np.isnan(np.asarray(table.best_branch)), ~table.reachable)


def _trilinear_psi(ds, tip):
    """Circular trilinear interpolation of the map's best arm angle at tip (3,) by NumPy loops
    (the rule of racjax.maps.lookup): None at a peak switch (a corner > pi/2 from the nearest)."""
    axes = [ds.x.values, ds.y.values, ds.z.values]
    lo, t = [], []
    for c, p in zip(axes, tip):
        i = min(max(int(np.searchsorted(c, p, side="right")) - 1, 0), len(c) - 2)
        lo.append(i)
        t.append((p - c[i]) / (c[i + 1] - c[i]))
    corners, weights = [], []
    for d in np.ndindex(2, 2, 2):
        corners.append(tuple(lo[k] + d[k] for k in range(3)))
        weights.append(np.prod([t[k] if d[k] else 1 - t[k] for k in range(3)]))
    psi = np.array([ds.best_arm_angle.values[c] for c in corners])
    ref = psi[int(np.argmax(weights))]
    delta = np.angle(np.exp(1j * (psi - ref)))
    if np.any(np.abs(delta) > np.pi / 2):
        return None
    return float(np.mod(ref + np.dot(weights, delta), 2 * np.pi))


@pytest.mark.slow
def test_lookup_table_of_a_general_arm(talos_map_file, talos_map, tmp_path):
    """LookupTable on a general arm's map (read back from the HDF5 file, robot rebuilt from its
    attributes): at the nodes, the map's best q; off the grid, q reaching the query tip at the
    interpolated arm angle (Pinocchio placements and a NumPy interpolation); NPZ round trip;
    jit/vmap of the pure query."""
    import jax

    from racjax.maps.lookup import FLAG_BRANCH_SWITCH, FLAG_UNREACHABLE, LookupTable, query

    robot, path = talos_map_file
    _, ds = talos_map
    ref = talos_pin(robot)
    table = LookupTable.from_hdf5(path)
    assert table.general
    branch = ds.best_branch.values
    np.testing.assert_array_equal(np.asarray(table.best_branch), branch)
    ok = ds.reachable.values.astype(bool)
    tips = np.stack(np.meshgrid(ds.x, ds.y, ds.z, indexing="ij"), axis=-1)
    res = table(tips.reshape(-1, 3))
    q_map = ds.best_joint_angles.values.reshape(-1, robot.num_joints)
    flat = ok.reshape(-1)
    np.testing.assert_array_equal(np.asarray(res.valid), flat)
    np.testing.assert_allclose(np.asarray(res.q)[flat], q_map[flat], atol=1e-8)
    np.testing.assert_array_equal(
        np.asarray(res.arm_angle)[flat], ds.best_arm_angle.values.reshape(-1)[flat]
    )
    assert np.all(np.asarray(res.flags)[~flat] & FLAG_UNREACHABLE)
    assert not np.any(np.asarray(res.flags)[flat] & FLAG_BRANCH_SWITCH)  # its own solution
    assert np.all(np.isnan(np.asarray(res.q)[~flat]))
    for q, tip in zip(np.asarray(res.q)[flat], tips.reshape(-1, 3)[flat]):
        _, tip_ref = literal_arm_angle(ref, robot, q, "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, tip, atol=1e-9)

    # off the grid: tips in cells whose corners are all reachable and on one peak
    rng = np.random.default_rng(3)
    lo = np.array([ds.x.values[0], ds.y.values[0], ds.z.values[0]])
    hi = np.array([ds.x.values[-1], ds.y.values[-1], ds.z.values[-1]])
    queries, expected = [], []
    for p in rng.uniform(lo, hi, (200, 3)):
        idx = [
            int(np.clip(np.searchsorted(c, v) - 1, 0, len(c) - 2))
            for c, v in zip((ds.x.values, ds.y.values, ds.z.values), p)
        ]
        if not ok[idx[0] : idx[0] + 2, idx[1] : idx[1] + 2, idx[2] : idx[2] + 2].all():
            continue
        psi = _trilinear_psi(ds, p)
        if psi is not None:
            queries.append(p)
            expected.append(psi)
        if len(queries) == 12:
            break
    assert len(queries) >= 6
    queries = np.array(queries)
    res = table(queries)
    # the warm-started IK converged everywhere (where the nearest corner's branch does not
    # reach the query, from another start: flagged)
    assert np.all(np.asarray(res.valid))
    assert np.all((np.asarray(res.flags) & ~FLAG_BRANCH_SWITCH) == 0)
    d = np.angle(np.exp(1j * (np.asarray(res.arm_angle) - np.array(expected))))
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    rest = np.asarray(robot.rest_configuration())
    passive = list(robot.passive_index)
    for q, tip, psi in zip(np.asarray(res.q), queries, np.asarray(res.arm_angle)):
        psi_ref, tip_ref = literal_arm_angle(ref, robot, q, "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, tip, atol=1e-9)
        assert abs(np.angle(np.exp(1j * (psi_ref - psi)))) < 1e-8
        np.testing.assert_array_equal(q[passive], rest[passive])

    # the pure query under the caller's jit and vmap gives the same
    mine = jax.jit(jax.vmap(lambda t: query(table, t)))(queries)
    np.testing.assert_allclose(np.asarray(mine.q), np.asarray(res.q), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(mine.flags), np.asarray(res.flags))
    assert np.any(np.asarray(res.flags) & FLAG_BRANCH_SWITCH)  # the fallback is exercised

    # NPZ round trip (robot rebuilt from the file) and from_arrays of the map's variables
    table.to_npz(tmp_path / "talos.npz")
    with np.load(tmp_path / "talos.npz") as npz:
        assert npz["best_joint_angles"].shape == ok.shape + (robot.num_joints,)
        assert str(npz["elbow_joint"]) == "arm_left_4_joint"
    again = LookupTable.from_npz(tmp_path / "talos.npz")
    direct = LookupTable.from_arrays(
        robot,
        ds.x,
        ds.y,
        ds.z,
        ds.best_arm_angle,
        ds.best_measure,
        ok,
        best_joint_angles=ds.best_joint_angles,
        best_branch=ds.best_branch,
    )
    for other in (again, direct):
        assert other.general
        np.testing.assert_array_equal(np.asarray(other.best_branch), branch)
        np.testing.assert_array_equal(
            np.asarray(other.best_joint_angles), np.asarray(table.best_joint_angles)
        )
        r2 = other(queries)
        np.testing.assert_array_equal(np.asarray(r2.q), np.asarray(res.q))
        np.testing.assert_array_equal(np.asarray(r2.flags), np.asarray(res.flags))
