import numpy as np
import pytest

from robots.pinocchio_panda import load_pinocchio_panda


@pytest.fixture(scope="session")
def panda():
    return load_pinocchio_panda()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
