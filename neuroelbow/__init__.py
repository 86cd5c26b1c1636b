"""neuroelbow: a motor-unit-pool, per-unit Hill-muscle elbow simulator on MuJoCo.

The core (this package) imports neither rerun nor matplotlib; those live in ``viz``.
"""

__version__ = "0.1.0"
