import os

os.environ.setdefault("RERUN_ANALYTICS", "false")

import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow.params import ModelParams
from neuroelbow.plant import Plant


@pytest.fixture(scope="session")
def model():
    import neuroelbow as ne

    return ne.Model()


@pytest.fixture(scope="session")
def params(model):
    return model.params


@pytest.fixture(scope="session")
def plant(model):
    return model.plant


def keys_for(n, seed=0, stream=0, n_units=60):
    return engine.trial_keys(seed, stream, np.arange(n), 2, n_units)
