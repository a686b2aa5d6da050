import numpy as np
import pytest

from robots.pinocchio_panda import load_pinocchio_panda


@pytest.fixture(scope="session")
def panda():
    return load_pinocchio_panda()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# Property tests run the same examples every time (no flaky CI); `HYPOTHESIS_PROFILE=explore`
# searches afresh with more examples.
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=2000)
import os  # noqa: E402

settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
