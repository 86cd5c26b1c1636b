import os

os.environ.setdefault("RERUN_ANALYTICS", "false")

import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow.params import ModelParams
from neuroelbow.plant import Plant


@pytest.fixture(scope="session")
def params():
    return ModelParams()


@pytest.fixture(scope="session")
def plant(params):
    return Plant.load(params.plant)


def keys_for(n, seed=0, stream=0, cond=0, n_units=60):
    return engine.trial_keys(seed, stream, cond, np.arange(n), 2, n_units)
