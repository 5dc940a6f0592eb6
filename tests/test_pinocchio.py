"""Kinematics and rigid-body dynamics against Pinocchio (independent oracle), same URDF text.

Pinocchio builds its own model from the URDF the Robot was loaded from (``robot.urdf``), so
the URDF reading (fixed-joint folding, rpy, inertial frames, unaligned axes) is checked too.
Continuous joints are nq = 2 (cos, sin) in Pinocchio; revolute ones nq = 1.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax

pin = pytest.importorskip("pinocchio")

N_CONFIGS = 50
RTOL = 1e-10


def _pin_model(robot):
    model = pin.buildModelFromXML(robot.urdf)
    names = [model.names[j] for j in range(1, model.njoints)]
    assert sorted(names) == sorted(robot.joint_names)
    return model


def _pin_q(model, robot, q):
    """racjax q (N,) -> Pinocchio configuration (nq,)."""
    qp = np.zeros(model.nq)
    for k, name in enumerate(robot.joint_names):
        j = model.getJointId(name)
        iq, nq = model.joints[j].idx_q, model.joints[j].nq
        if nq == 2:  # continuous: (cos, sin)
            qp[iq : iq + 2] = np.cos(q[k]), np.sin(q[k])
        else:
            assert nq == 1
            qp[iq] = q[k]
    return qp


def _v_perm(model, robot):
    """Index into Pinocchio's velocity vector for each racjax joint."""
    return np.array([model.joints[model.getJointId(n)].idx_v for n in robot.joint_names])


def _close(actual, expected, rtol=RTOL):
    """Elementwise rtol, with an absolute floor of rtol times the array's largest entry."""
    expected = np.asarray(expected)
    np.testing.assert_allclose(
        np.asarray(actual), expected, rtol=rtol, atol=rtol * max(np.abs(expected).max(), 1e-300)
    )


def _configs(robot, seed):
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(robot.lower), -np.pi)
    hi = np.minimum(np.asarray(robot.upper), np.pi)
    return rng.uniform(lo, hi, size=(N_CONFIGS, robot.num_joints))


@jax.jit
def _ours(robot, qs, vs):
    def one(q, v):
        frames = racjax.forward_kinematics(robot, q)
        return (
            racjax.tip_position(robot, q),
            racjax.tip_jacobian(robot, q),
            racjax.mass_matrix(robot, q),
            racjax.gravity_torque(robot, q),
            racjax.coriolis_centrifugal(robot, q, v),
            frames.W_R,
            frames.W_p,
            racjax.kinetic_energy(robot, q, v),
            racjax.potential_energy(robot, q),
        )

    return jax.vmap(one)(qs, vs)


def _oracle(robot, qs, vs):
    model = _pin_model(robot)
    data = model.createData()
    fid = model.getFrameId(robot.tip_name)
    perm = _v_perm(model, robot)
    out = {k: [] for k in ("r", "J", "M", "g", "h", "R", "p", "T", "V")}
    for q, v in zip(qs, vs):
        qp = _pin_q(model, robot, q)
        vp = np.zeros(model.nv)
        vp[perm] = v
        pin.forwardKinematics(model, data, qp)
        pin.updateFramePlacements(model, data)
        out["r"].append(data.oMf[fid].translation.copy())
        J = pin.computeFrameJacobian(model, data, qp, fid, pin.LOCAL_WORLD_ALIGNED)
        out["J"].append(J[:3][:, perm])
        M = pin.crba(model, data, qp)
        M = np.triu(M) + np.triu(M, 1).T
        out["M"].append(M[np.ix_(perm, perm)])
        g = pin.computeGeneralizedGravity(model, data, qp)
        out["g"].append(g[perm].copy())
        h = pin.rnea(model, data, qp, vp, np.zeros(model.nv)) - g
        out["h"].append(h[perm].copy())
        joints = [model.getJointId(n) for n in robot.joint_names]
        out["R"].append(np.array([data.oMi[j].rotation for j in joints]))
        out["p"].append(np.array([data.oMi[j].translation for j in joints]))
        out["T"].append(pin.computeKineticEnergy(model, data, qp, vp))
        out["V"].append(pin.computePotentialEnergy(model, data, qp))
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module", params=["paper", "arm7"])
def compared(request):
    robot = request.getfixturevalue(request.param)
    qs = _configs(robot, seed=1 if request.param == "paper" else 2)
    vs = np.random.default_rng(3).normal(0.0, 2.0, size=qs.shape)
    keys = ["r", "J", "M", "g", "h", "R", "p", "T", "V"]
    mine = dict(zip(keys, (np.asarray(x) for x in _ours(robot, qs, vs))))
    return robot, mine, _oracle(robot, qs, vs)


def test_configuration_count(compared):
    _, mine, ref = compared
    assert mine["r"].shape == ref["r"].shape == (N_CONFIGS, 3)


def test_tip_position(compared):
    _, mine, ref = compared
    for a, b in zip(mine["r"], ref["r"]):
        _close(a, b)


def test_tip_jacobian(compared):
    robot, mine, ref = compared
    assert mine["J"].shape == (N_CONFIGS, 3, robot.num_joints)
    for a, b in zip(mine["J"], ref["J"]):
        _close(a, b)


def test_mass_matrix(compared):
    robot, mine, ref = compared
    assert mine["M"].shape == (N_CONFIGS, robot.num_joints, robot.num_joints)
    for a, b in zip(mine["M"], ref["M"]):
        _close(a, b)


def test_gravity_torque(compared):
    _, mine, ref = compared
    for a, b in zip(mine["g"], ref["g"]):
        _close(a, b)


def test_coriolis_centrifugal(compared):
    _, mine, ref = compared
    for a, b in zip(mine["h"], ref["h"]):
        _close(a, b, rtol=1e-9)


def test_joint_frames(compared):
    _, mine, ref = compared
    for k in range(N_CONFIGS):
        _close(mine["R"][k], ref["R"][k])
        _close(mine["p"][k], ref["p"][k])


def test_energies(compared):
    _, mine, ref = compared
    _close(mine["T"], ref["T"])
    # potential energy: both relative to the world origin (V = -sum m_i g . com_i)
    _close(mine["V"], ref["V"])


def test_total_mass_matches_urdf(paper, arm7):
    # the fixed mount and tool links are folded into the moving links they hang on
    for robot in (paper, arm7):
        model = _pin_model(robot)
        data = model.createData()
        total = pin.computeTotalMass(model, data)
        np.testing.assert_allclose(float(jnp.sum(robot.link_mass)), total, rtol=1e-14)
