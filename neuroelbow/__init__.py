"""neuroelbow: a motor-unit-pool, per-unit Hill-muscle elbow simulator on MuJoCo.

The Python API (the user guide's "Python" page, docs/guide/python.md):

    import neuroelbow as ne
    model = ne.Model()
    iso = ne.isometric(model, target_mvc=[2, 5, 10], trials=20, seed=0)
    iso.to_frame()

The core (this package) imports neither rerun nor matplotlib; those live in
``neuroelbow.viz`` (the folder ``viz/`` of the source tree), which the core never imports.

Importing the package is cheap and changes nothing outside it: the names below
(``ne.Model``, ``from neuroelbow import isometric``, ...) and the submodules
(``ne.engine``) are imported when first used (PEP 562), so ``import neuroelbow``
and ``neuroelbow --help`` load neither numba, MuJoCo nor SciPy.
"""

from __future__ import annotations

import importlib
import os
import sys
import types
from typing import TYPE_CHECKING

from .version import __version__

# name -> the submodule that defines it
_EXPORTS = {
    "ResourceError": "engine", "SimulationError": "engine",
    "CalibrationError": "isometric",
    "ModelParams": "params", "ParameterError": "params",
    "MJCFError": "plant",
    **dict.fromkeys(("FIELDS", "Field", "FlexionResult", "IsometricResult", "Model", "SweepResult",
                     "flexion", "isometric", "load_params", "sweep"), "scenarios"),
    **dict.fromkeys(("ReplayResult", "replay"), "replayer"),
    **dict.fromkeys(("StudyResult", "load_study", "replay_study", "run_study"), "study"),
}

__all__ = ["__version__", "Model", "ModelParams", "Field", "FIELDS", "isometric", "flexion", "sweep", "replay",
           "load_params", "IsometricResult", "FlexionResult", "SweepResult", "ReplayResult", "ParameterError",
           "SimulationError", "ResourceError", "CalibrationError", "MJCFError",
           "load_study", "run_study", "replay_study", "StudyResult"]

if TYPE_CHECKING:  # for type checkers and editors; at run time __getattr__ imports them
    from .engine import ResourceError, SimulationError
    from .isometric import CalibrationError
    from .params import ModelParams, ParameterError
    from .plant import MJCFError
    from .replayer import ReplayResult, replay
    from .scenarios import (FIELDS, Field, FlexionResult, IsometricResult, Model, SweepResult, flexion, isometric,
                            load_params, sweep)
    from .study import StudyResult, load_study, replay_study, run_study


def _source_checkout_viz() -> None:
    """A source checkout run without installing (PYTHONPATH=the checkout): the viewers'
    folder viz/ sits beside this package, and an install maps it to neuroelbow.viz
    (pyproject.toml, [tool.setuptools.package-dir]).  Give it the same name here, as
    an editable install's finder does: neuroelbow.viz is viz/__init__.py (a docstring,
    no imports), its submodules are found in viz/.  Installed (no pyproject.toml beside
    the package, neuroelbow/viz present) nothing happens."""
    here = os.path.dirname(os.path.realpath(__file__))
    root = os.path.dirname(here)
    init = os.path.join(root, "viz", "__init__.py")
    if (os.path.isfile(os.path.join(root, "pyproject.toml")) and os.path.isfile(init)
            and not os.path.exists(os.path.join(here, "viz"))):
        import importlib.util

        spec = importlib.util.spec_from_file_location(f"{__name__}.viz", init,
                                                      submodule_search_locations=[os.path.dirname(init)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)


_source_checkout_viz()


def __getattr__(name: str):
    """ne.X for X in __all__, and ne.<submodule>: imported on first use, then kept."""
    if name.startswith("__"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:  # seconds (numba, MuJoCo, SciPy): Ctrl-C meanwhile ends the command line in one line
        if name in _EXPORTS:
            value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        else:
            try:
                value = importlib.import_module(f".{name}", __name__)
            except ModuleNotFoundError as e:
                if e.name != f"{__name__}.{name}":
                    raise
                raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    except KeyboardInterrupt:
        from .cli import interrupted_at_import

        interrupted_at_import()  # SystemExit(130) for the command; else raised again
        raise
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """This package's module type: a name of the API that is also a submodule's name
    (``ne.isometric``, the function of neuroelbow.scenarios, and the module
    neuroelbow.isometric) stays the API's when the submodule is imported, which would
    otherwise bind the module to it.  (The submodule is sys.modules["neuroelbow.X"].)"""

    def __setattr__(self, name, value):
        if name in _EXPORTS and isinstance(value, types.ModuleType) and value.__name__ == f"{__name__}.{name}":
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
