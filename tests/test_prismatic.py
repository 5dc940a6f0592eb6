"""A prismatic passive joint through every layer: kinematics and dynamics (Pinocchio), the modal
analysis and measure (literal eqs. 8-17), gradients (finite differences), both resolvers, a
map and its lookup table, the simulation.

The robot is the paper's arm whose waist stands on a passive vertical lift (prismatic, k_p in
N/m) and whose torso carries a locked head on a branch (a URDF tree, so the map's robot must
be rebuilt with its locks). The resolvers, map and simulation run in the slow tier (the
generic route compiles for minutes on a shared CPU).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import PinChain

import racjax
from racjax.batch.fast_kernel import fast_path_reason
from racjax.maps.runner import map_workspace
from racjax.maps.spec import Axis, GridSpec

LIFT = """<joint name="lift" type="prismatic">
    <parent link="world"/>
    <child link="column"/>
    <origin xyz="0 0 -0.4" rpy="0 0 0"/>
    <axis xyz="0 0 2"/>
    <limit lower="-0.2" upper="0.3" effort="0" velocity="0"/>
  </joint>
  <link name="column">
    <inertial>
      <origin xyz="0 0 0.2" rpy="0 0 0"/>
      <mass value="8.0"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="waist" type="continuous">
    <parent link="column"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/>"""
HEAD = """<joint name="neck" type="revolute">
    <parent link="torso"/>
    <child link="head"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="0" velocity="0"/>
  </joint>
  <link name="head">
    <inertial>
      <origin xyz="0.05 0 0.1" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
  </link>
</robot>"""
PASSIVE = {"lift": (2.0e5, 40.0, 0.05), "waist": (3.0e4, 6.0)}
LOCKED = {"neck": 0.3}


@pytest.fixture(scope="module")
def lift_urdf(paper):
    text = paper.urdf
    old = '<joint name="waist" type="continuous">\n    <parent link="world"/>'
    assert old in text
    return text.replace(old, LIFT).replace("</robot>", HEAD)


@pytest.fixture(scope="module")
def lift(lift_urdf):
    return racjax.parse_urdf(lift_urdf, passive=PASSIVE, locked=LOCKED)


def test_structure(lift):
    assert lift.joint_names[:2] == ("lift", "waist") and lift.prismatic[:2] == (True, False)
    assert lift.arm_joints == (2, 3, 4, 5)  # the arm-angle IK stands on a prismatic base
    assert lift.reduction() == {"base": "", "locked": {"neck": 0.3}}
    assert "prismatic" in fast_path_reason(lift)
    np.testing.assert_allclose(lift.axis[0], [0, 0, 1])


@pytest.mark.slow
def test_against_pinocchio_and_literal_modes(lift, lift_urdf, oracle):
    ref = PinChain(lift_urdf, list(lift.joint_names), "tip", LOCKED)
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = rng.uniform(-1.0, 1.0, lift.num_joints)
        q[0] = rng.uniform(-0.2, 0.3)
        r, M, J = ref.tip_M_J(q)
        np.testing.assert_allclose(racjax.tip_position(lift, q), r, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(racjax.mass_matrix(lift, q), M, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(racjax.tip_jacobian(lift, q), J, rtol=1e-12, atol=1e-14)
        kp, kv = np.array([2.0e5, 3.0e4]), np.array([40.0, 6.0])
        omega, _, R, _ = oracle.literal_modes(M, J, [0, 1], kp, kv)
        w = [np.linalg.eigvalsh(Ri + Ri.T)[0] for Ri in R]
        scale = np.abs(R).max()
        for method in ("reduced", "state_space"):
            modes = racjax.modal_analysis(lift, q, method=method)
            np.testing.assert_allclose(modes.omega, omega, rtol=1e-9)
            got = racjax.rac_measure(lift, q, method=method)
            np.testing.assert_allclose(got, w, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(float(jnp.sum(lift.link_mass)), ref.total_mass, rtol=1e-14)


@pytest.mark.slow
def test_gravity_and_gradient_by_finite_differences(lift):
    q = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, lift.num_joints))
    # g(q) = dV/dq: for the lift, the total weight moved (N), sign included
    g = racjax.gravity_torque(lift, q)
    np.testing.assert_allclose(g[0], 9.81 * float(jnp.sum(lift.link_mass)), rtol=1e-12)
    f = lambda x: racjax.rac_measure(lift, x)[0]
    grad = jax.grad(f)(q)
    h = 1e-6
    # the lift (k = 0) moves the whole arm vertically: w does not change, so its derivative is 0
    # up to rounding and is compared with an absolute tolerance on the gradient's scale
    scale = float(jnp.abs(grad).max())
    for k in (0, 3):
        e = jnp.zeros_like(q).at[k].set(h)
        fd = (f(q + e) - f(q - e)) / (2 * h)
        np.testing.assert_allclose(grad[k], fd, rtol=1e-5, atol=1e-9 * scale)


@pytest.mark.slow
def test_arm_angle_resolver_and_projected_gradient(lift):
    tips = np.array([[0.3, 0.35, -0.15], [0.1, 0.4, 0.0]])
    res = racjax.best_arm_angle(lift, tips, objective="weighted")
    assert np.all(res.valid)
    psi = np.linspace(-np.pi, np.pi, 721)
    for t, tip in enumerate(tips):
        q, ok = jax.vmap(lambda p, tip=tip: racjax.arm_angle_ik(lift, tip, p))(psi)
        w = jax.vmap(lambda x: jnp.sum(racjax.rac_measure(lift, x)))(q)
        sampled = np.nanmax(np.where(ok, w, np.nan))
        assert res.measure[t] >= sampled - 1e-12
        assert res.measure[t] <= sampled + 1e-3 * abs(sampled)
    start = res.q[0]
    pg = racjax.resolve_redundancy(lift, tips[0], start, objective="weighted")
    np.testing.assert_allclose(racjax.tip_position(lift, pg.q[0]), tips[0], atol=1e-9)
    assert pg.q[0, 0] == 0.05  # the passive lift stays at its equilibrium
    assert float(pg.measure[0]) >= res.measure[0] - 1e-9


@pytest.mark.slow
def test_map_lookup_and_simulation(lift, tmp_path):
    grid = GridSpec(Axis(0.2, 0.3, 2), Axis(0.35, 0.35, 1), Axis(-0.15, -0.15, 1), num_angles=8)
    out = tmp_path / "lift.h5"
    map_workspace(lift, grid, out, progress=False, log=lambda _: None)
    from racjax.cli.info import format_summary
    from racjax.maps.readers import map_summary

    info = format_summary(map_summary(out))  # racjax info: the lift's units are linear
    (lift_name,) = [n for n, t in zip(lift.joint_names, lift.joint_types) if t == "prismatic"]
    assert f"{lift_name} (kp " in info and "N/m, kv" in info and "N s/m, rest" in info
    assert "N m/rad" not in info.split(f"{lift_name} (kp ")[1].split(")")[0]
    table = racjax.LookupTable.from_hdf5(out)  # rebuilt from the file's URDF text and locks
    assert table.robot.joint_types == lift.joint_types
    assert table.robot.reduction() == lift.reduction()
    np.testing.assert_array_equal(table.robot.link_mass, lift.link_mass)
    hit = table(np.array([0.25, 0.35, -0.15]))
    assert bool(np.all(np.isfinite(np.asarray(hit.q))))
    npz = tmp_path / "lift.npz"
    table.to_npz(npz)
    assert racjax.LookupTable.from_npz(npz).robot.reduction() == lift.reduction()
    q_d = np.asarray(hit.q)
    r_d = np.asarray(racjax.tip_position(lift, q_d))
    q0 = racjax.release_state(lift, q_d, [0.0, 0.0, 0.002])
    sim = racjax.simulate(lift, r_d, q0, duration=0.05, samples=11)
    assert np.all(np.isfinite(sim.q)) and np.linalg.norm(sim.tip_error[-1]) < 0.01
