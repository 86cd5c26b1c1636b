"""neuroelbow: a motor-unit-pool, per-unit Hill-muscle elbow simulator on MuJoCo.

The Python API (see README, "Python"):

    import neuroelbow as ne
    model = ne.Model()
    iso = ne.isometric(model, target_mvc=[2, 5, 10], trials=20, seed=0)
    iso.to_frame()

The core (this package) imports neither rerun nor matplotlib; those live in ``viz``.
"""

from .version import __version__  # noqa: E402

try:  # seconds (numba, MuJoCo, SciPy): Ctrl-C meanwhile ends the command line in one line
    from .engine import ResourceError, SimulationError  # noqa: E402
    from .isometric import CalibrationError  # noqa: E402
    from .params import ModelParams, ParameterError  # noqa: E402
    from .plant import MJCFError  # noqa: E402
    from .replayer import ReplayResult, replay  # noqa: E402
    from .scenarios import (  # noqa: E402
        FIELDS, Field, FlexionResult, IsometricResult, Model, SweepResult, flexion, isometric, load_params, sweep)
    from .study import StudyResult, load_study, replay_study, run_study  # noqa: E402
except KeyboardInterrupt:
    from .cli import interrupted_at_import

    interrupted_at_import()  # SystemExit(130) for the command; else raised again
    raise

__all__ = ["__version__", "Model", "ModelParams", "Field", "FIELDS", "isometric", "flexion", "sweep", "replay",
           "load_params", "IsometricResult", "FlexionResult", "SweepResult", "ReplayResult", "ParameterError",
           "SimulationError", "ResourceError", "CalibrationError", "MJCFError",
           "load_study", "run_study", "replay_study", "StudyResult"]
