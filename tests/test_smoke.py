import jax.numpy as jnp
import numpy as np

import racjax


def test_readme_example_runs(paper):
    q, ok = racjax.arm_angle_ik(paper, jnp.array([0.2, 0.4, -0.2]), 0.5)
    assert bool(ok)
    np.testing.assert_allclose(racjax.tip_position(paper, q), [0.2, 0.4, -0.2], atol=1e-12)
    w = racjax.rac_measure(paper, q)
    assert w.shape == (1,) and w.dtype == jnp.float64 and float(w[0]) <= 0.0


def test_robot_replace_and_astype(paper):
    r = paper.replace(damping=[5.0], stiffness=np.array([1e4]))
    assert isinstance(r.damping, jnp.ndarray) and r.damping.dtype == jnp.float64
    np.testing.assert_array_equal(r.stiffness, [1e4])
    assert r.joint_names == paper.joint_names and paper.damping[0] == 2.0  # original untouched
    r32 = paper.astype(jnp.float32)
    assert all(
        getattr(r32, f).dtype == jnp.float32
        for f in ("origin_xyz", "link_mass", "stiffness", "gravity")
    )
    try:
        paper.replace(mass=1.0)
    except ValueError as exc:
        assert "mass" in str(exc)
    else:
        raise AssertionError("unknown field accepted")
