import numpy as np
import pytest

from compdesign import load_problem


@pytest.fixture(scope="session")
def phi():
    return load_problem("phi")


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)
