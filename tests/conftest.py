from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

DATA = Path(__file__).parent / "data"
ARM7_URDF = DATA / "arm7_base2.urdf"
#: passive parameters of tests/data/arm7_base2.urdf (stiffness N m/rad, damping N m s/rad)
ARM7_PASSIVE = {"waist": (3.0e4, 2.0), "tilt": (5.0e4, 3.0)}


@pytest.fixture(scope="session")
def paper():
    import racjax

    return racjax.paper_robot()


@pytest.fixture(scope="session")
def arm7():
    """7-joint arm on a 2-joint flexible base (m = 2), tests/data/arm7_base2.urdf."""
    import racjax

    return racjax.load_urdf(ARM7_URDF, passive=ARM7_PASSIVE, tip="tip")
