import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def paper():
    import racjax

    return racjax.paper_robot()
