"""Same seed, same output; different seeds differ; batched = one at a time, bit for bit."""

import numpy as np

from neuroelbow import engine
from neuroelbow import kernels as K


def _run(params, plant, seed, trials, e=15.0, nsteps=800):
    keys = engine.trial_keys(seed, 0, trials, 2, 60)
    return engine.run(params, plant, keys, nsteps, excitation=np.array([[e, 0.0]])).hist


def test_same_seed_identical_different_seed_differs(params, plant):
    a = _run(params, plant, 1, [0, 1])
    b = _run(params, plant, 1, [0, 1])
    c = _run(params, plant, 2, [0, 1])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[:, 0], c[:, 0])
    assert not np.array_equal(a[0, 0], a[1, 0]), "trials of one run are independent"


def test_batched_equals_one_at_a_time_at_any_thread_count(params, plant):
    batched = _run(params, plant, 5, np.arange(6))
    old = K.get_num_threads()
    try:
        K.set_num_threads(1)
        singles = np.concatenate([_run(params, plant, 5, [j]) for j in range(6)])
        shuffled = _run(params, plant, 5, [4, 2, 0, 5, 1, 3])
    finally:
        K.set_num_threads(old)
    np.testing.assert_array_equal(batched, singles)
    np.testing.assert_array_equal(batched[[4, 2, 0, 5, 1, 3]], shuffled)
