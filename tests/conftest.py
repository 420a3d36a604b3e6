import numpy as np
import pytest

from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import SEDAN


@pytest.fixture
def rng():
    return np.random.default_rng(20130626)


@pytest.fixture
def fine_model():
    """The paper's operating point: 30 m/s, 10 m look-ahead, Tc = 10 ms."""
    return discretise(lateral_error_model(SEDAN, 30.0, 10.0), 0.01)
