import jax.numpy as jnp
import numpy as np

import racjax


def test_readme_example_runs(paper):
    q, ok = racjax.arm_angle_ik(paper, jnp.array([0.2, 0.4, -0.2]), 0.5)
    assert bool(ok)
    np.testing.assert_allclose(racjax.tip_position(paper, q), [0.2, 0.4, -0.2], atol=1e-12)
    w = racjax.rac_measure(paper, q)
    assert w.shape == (1,) and w.dtype == jnp.float64 and float(w[0]) <= 0.0
