"""The model of the Python API: parameters and the MJCF, built once into the plant
(:class:`Model`), and load_params (a TOML file, a shipped set's name, a dict)."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path


from .version import __version__
from .movement import inverse_table
from .params import ModelParams, ParameterError, bad_value
from .plant import Plant



# ======================================================================================
# The model: parameters + MJCF, one source of truth for the plant
# ======================================================================================
def path_arg(name: str, v) -> Path:
    """A file's path as the API was given it (a str or os.PathLike): refused as a
    ParameterError when it is of another type, empty, or too long for the system."""
    text = os.fspath(v) if isinstance(v, os.PathLike) else v
    if not isinstance(text, str):
        raise bad_value(name, v, "must be a file's path (a str or pathlib.Path)")
    if not text.strip():
        raise bad_value(name, text, "is an empty path; give a file's path")
    if "\0" in text:
        raise bad_value(name, text, "is not a path (it holds a NUL character)")
    try:
        os.stat(text)
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            raise bad_value(name, text, f"is too long a path for this system ({len(text)} characters)") from None
    return Path(text)


def load_params(source, base: ModelParams | None = None) -> ModelParams:
    """ModelParams from a TOML file ([pool], [muscle], [plant], [controller] tables),
    a result JSON written by neuroelbow (its "params"), or a dict of the same shape.
    Unknown names and out-of-range values raise ParameterError naming them.
    A string that names a shipped parameter set (neuroelbow.paramsets, e.g.
    "paper", "common-drive") and is not an existing file loads that set."""
    if isinstance(source, ModelParams):
        return source
    if isinstance(source, dict):
        return ModelParams.from_dict(source, base)
    from . import paramsets

    if not isinstance(source, (str, os.PathLike)):
        raise bad_value("params", source, "must be a ModelParams, a dict of overrides by group "
                        "({\"muscle\": {...}}), a shipped set's name or a TOML / result JSON file's path")
    if isinstance(source, str) and source in paramsets.names() and not Path(source).is_file():
        return paramsets.load_named(source, base)
    if isinstance(source, str) and not source.strip():
        raise bad_value("params", source, f"is empty; give a file's path or a shipped parameter set's name "
                        f"({', '.join(paramsets.names())})")
    path_arg("params", source)
    if isinstance(source, str) and source in paramsets.names() and not Path(source).is_file():
        return paramsets.load_named(source, base)
    p = Path(source)
    where = f"params file {str(source)!r}"
    if not p.is_file():
        from . import paramsets

        raise ParameterError(f"{where}: file does not exist (nor is it a shipped parameter set: "
                             f"{', '.join(paramsets.names())})")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ParameterError(f"{where}: cannot be read ({e.__class__.__name__})") from None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ParameterError(f"{where}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if isinstance(data, dict) and "params" in data:
            data = data["params"]
    else:
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ParameterError(f"{where}: not valid TOML ({e})") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{where}: expected tables pool / muscle / plant / controller")
    try:
        return ModelParams.from_dict(data, base)
    except ParameterError as e:
        raise ParameterError(f"{where}: {e}") from None


class Model:
    """The model a scenario runs: parameters and the MJCF forearm built from them.

    params: None (defaults), a ModelParams, a dict of overrides by group
    (``{"muscle": {"tau_act_s": 0.05}}``), or the path of a TOML file or result JSON.
    mjcf: the path of a forearm MJCF of your own (default: the packaged one), or
    mjcf_xml its text.  The plant is always built from ``params.plant``, so the two
    cannot disagree; ``replace`` gives a model with other parameters."""

    def __init__(self, params=None, mjcf=None, *, mjcf_xml: str | None = None):
        if mjcf is not None:
            mjcf = path_arg("mjcf", mjcf)
        if mjcf_xml is not None and not isinstance(mjcf_xml, str):
            raise bad_value("mjcf_xml", mjcf_xml, "must be the MJCF's text (a str)")
        self.params = load_params(params) if params is not None else ModelParams()
        self.mjcf_path = None if mjcf is None else str(mjcf)
        self.plant = Plant.load(self.params.plant, path=mjcf, xml=mjcf_xml)

    def replace(self, **groups) -> "Model":
        """A model with some parameters changed, e.g. ``model.replace(pool={"isi_cv": 0})``."""
        new = object.__new__(Model)
        new.params = ModelParams.from_dict(groups, self.params)
        new.mjcf_path = self.mjcf_path
        new.plant = self.plant if new.params.plant == self.params.plant else Plant.load(
            new.params.plant, path=self.mjcf_path, xml=self.plant.xml)
        return new

    @property
    def mjcf(self) -> dict:
        """{"path" (as given, None = packaged), "sha256", "xml"}: what results record."""
        return self.plant.mjcf_record(self.mjcf_path)

    @property
    def static_mvc_force_n(self) -> float:
        """Noise-free static flexor force at E = 100 and l_mtc_ref (N): the %MVC
        reference of the movement scenarios."""
        return inverse_table(self.params, self.plant).mvc_force_n

    def __repr__(self):
        return f"Model(mjcf={self.mjcf_path or 'packaged forearm.xml'}, params={self.params})"


def as_model(model) -> Model:
    """The API's ``model`` argument as a Model: None is the default model; anything but
    a Model is refused (ParameterError)."""
    if model is None:
        return Model()
    if not isinstance(model, Model):
        raise ParameterError(f"model must be a neuroelbow.Model (or None for the defaults), not "
                             f"{type(model).__name__}")
    return model


def run_meta(model: Model) -> dict:
    """What every run's JSON records of its model: the package version, the full
    parameters and the MJCF's text (so a replay needs nothing else)."""
    return {"version": __version__, "params": model.params.to_dict(), "mjcf": model.mjcf}


def with_controller(model: Model, cocontraction_pct_mvc=None, feedback=None) -> Model:
    """model with a condition's controller settings (co-contraction %MVC, feedback on or
    off) where given; model itself where neither is."""
    over = {}
    if cocontraction_pct_mvc is not None:
        over["cocontraction_pct_mvc"] = cocontraction_pct_mvc
    if feedback is not None:
        over["feedback"] = feedback
    return model.replace(controller=over) if over else model
