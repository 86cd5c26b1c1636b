"""The `neuroelbow` command line.

Each scenario command parses and validates its flags into an ``inputs`` dict
(plain numbers and lists), then calls the scenario's runner with the model
parameters and the plant.  The result JSON records ``inputs``, the full ``params``,
the MJCF path, the seed and the version, so ``neuroelbow replay OUT.json`` re-runs
exactly the same thing and checks that it gets the same numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from . import __version__

EXIT_USAGE = 2
FIELDS = ("constant", "viscous", "none")


class UsageError(Exception):
    """A bad value a user typed; printed as one line, exit status 2."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- parsing of typed values ----------------------------------------------------------
def _float_list(text: str, name: str, *, lo=None, hi=None, lo_open=False, hi_open=False) -> list[float]:
    parts = [p.strip() for p in str(text).split(",")]
    if not str(text).strip() or any(p == "" for p in parts):
        raise UsageError(f"{name} {text!r} is not a comma-separated list of numbers (e.g. 2,5,10)")
    return [_number(p, name, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, whole=text) for p in parts]


def _number(text, name: str, *, lo=None, hi=None, lo_open=False, hi_open=False, whole=None) -> float:
    ctx = f"{name} {whole!r}: {text!r}" if whole is not None else f"{name} {text!r}"
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"{ctx} is not a number") from None
    if not math.isfinite(v):
        raise UsageError(f"{ctx} is not a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise UsageError(f"{ctx} must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise UsageError(f"{ctx} must be {'<' if hi_open else '<='} {hi:g}")
    return v


def _positive_int(text, name: str) -> int:
    try:
        v = int(str(text))
    except (TypeError, ValueError):
        raise UsageError(f"{name} {text!r} is not an integer") from None
    if v < 1:
        raise UsageError(f"{name} {text!r} must be a positive integer")
    return v


def _index(text, name: str) -> int:
    try:
        v = int(str(text))
    except (TypeError, ValueError):
        raise UsageError(f"{name} {text!r} is not a non-negative integer") from None
    if v < 0:
        raise UsageError(f"{name} {text!r} must be a non-negative integer")
    return v


def _seed(text) -> int:
    return _index(text, "--seed")


def _out_path(text: str | None, name: str):
    if text is None:
        return None
    p = Path(text)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{name} {text!r}: directory {str(parent)!r} does not exist")
    if p.is_dir():
        raise UsageError(f"{name} {text!r} is a directory, not a file")
    return p


# --- model: parameters file and MJCF -------------------------------------------------
def load_params_file(path: str):
    """ModelParams from a TOML file ([pool], [muscle], [plant] tables) or from a result
    JSON written by neuroelbow (its "params")."""
    from .params import ModelParams, ParameterError

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--params {path!r}: file does not exist")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"--params {path!r}: cannot be read ({e.__class__.__name__})") from None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise UsageError(f"--params {path!r}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if isinstance(data, dict) and "params" in data:
            data = data["params"]
    else:
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise UsageError(f"--params {path!r}: not valid TOML ({e})") from None
    if not isinstance(data, dict):
        raise UsageError(f"--params {path!r}: expected tables pool / muscle / plant")
    try:
        return ModelParams.from_dict(data)
    except ParameterError as e:
        raise UsageError(f"--params {path!r}: {e}") from None


def _model(params_path=None, mjcf=None, params=None):
    from .params import ModelParams
    from .plant import Plant

    if params is None:
        params = load_params_file(params_path) if params_path else ModelParams()
    if mjcf is not None and not Path(mjcf).is_file():
        raise UsageError(f"--mjcf {mjcf!r}: file does not exist")
    return params, Plant.load(params.plant, path=mjcf)


def _meta(params, mjcf) -> dict:
    return {"version": __version__, "params": params.to_dict(), "mjcf": mjcf}


# --- isometric ------------------------------------------------------------------------
def parse_isometric(args) -> dict:
    if (args.excitation is None) == (args.target_mvc is None):
        raise UsageError("give exactly one of --excitation or --target-mvc")
    exc = tgt = None
    if args.excitation is not None:
        exc = _float_list(args.excitation, "--excitation", lo=0.0, hi=100.0)
    else:
        tgt = _float_list(args.target_mvc, "--target-mvc", lo=0.0, hi=100.0, lo_open=True, hi_open=True)
    duration = _number(args.duration, "--duration", lo=0.0, lo_open=True)
    discard = _number(args.discard, "--discard", lo=0.0)
    if discard >= duration:
        raise UsageError(f"--discard {args.discard!r} s must be less than --duration {args.duration!r} s")
    return {"excitation": exc, "target_mvc_pct": tgt, "trials": _positive_int(args.trials, "--trials"),
            "duration_s": duration, "discard_s": discard, "seed": _seed(args.seed)}


def run_isometric_inputs(inputs: dict, params, plant, *, detail_trial=-1):
    from .isometric import IsometricProtocol, run_isometric

    protocol = IsometricProtocol(trials=inputs["trials"], duration_s=inputs["duration_s"],
                                 discard_s=inputs["discard_s"])
    nlev = len(inputs["excitation"] or inputs["target_mvc_pct"])
    _log(f"isometric: {nlev} level(s) x {protocol.trials} trials x {protocol.duration_s:g} s, "
         f"seed {inputs['seed']}")
    t0 = time.perf_counter()
    out, res = run_isometric(params, plant, excitations=inputs["excitation"],
                             target_mvc_pct=inputs["target_mvc_pct"], protocol=protocol,
                             seed=inputs["seed"], log=_log, detail_trial=detail_trial)
    out["wall_time_s"] = time.perf_counter() - t0
    return out, res


def _print_isometric(out: dict) -> None:
    print(f"MVC force: {out['mvc_force_n']:.1f} N   ({out['trials']} trials x {out['duration_s']:g} s, "
          f"first {out['discard_s']:g} s discarded; mean +- SD across trials)")
    print(f"{'level':>14} {'%MVC':>7} {'mean force (N)':>18} {'SD (N)':>16} {'CV (%)':>14} {'torque (N m)':>14}")
    for lv in out["levels"]:
        tag = (f"{lv['target_mvc_pct']:g} %MVC" if lv["target_mvc_pct"] is not None
               else f"E = {lv['excitation']:g}")
        m, s, c = lv["mean_force_n"], lv["sd_force_n"], lv["cv_force_pct"]
        print(f"{tag:>14} {lv['mean_force_mvc_pct']:7.2f} {m['mean']:10.2f} +- {m['sd']:5.2f} "
              f"{s['mean']:8.3f} +- {s['sd']:5.3f} {c['mean']:6.2f} +- {c['sd']:4.2f} "
              f"{lv['joint_torque_nm']['mean']:14.3f}")
    print(f"  E = excitation (units of the recruitment thresholds); excitation used at each level: "
          + ", ".join(f"{lv['excitation']:.3f}" for lv in out["levels"]))


# --- flexion and sweep -------------------------------------------------------------------
def _parse_flex_common(args) -> dict:
    if args.field not in FIELDS:
        raise UsageError(f"--field {args.field!r} is unknown; allowed: {', '.join(FIELDS)}")
    if args.feedback not in (None, "on", "off"):
        raise UsageError(f"--feedback {args.feedback!r} must be on or off")
    return {"amplitude_deg": _number(args.amplitude, "--amplitude", lo=0.0, lo_open=True),
            "start_deg": _number(args.start, "--start"),
            "field": args.field,
            # None: take the controller's value from the parameters (default or --params)
            "cocontraction_pct_mvc": None if args.cocontraction is None else
            _number(args.cocontraction, "--cocontraction", lo=0.0, hi=100.0, hi_open=True),
            "feedback": None if args.feedback is None else args.feedback == "on",
            "trials": _positive_int(args.trials, "--trials"), "seed": _seed(args.seed)}


def parse_flex(args) -> dict:
    d = _parse_flex_common(args)
    d["speed_deg_s"] = _number(args.speed, "--speed", lo=0.0, lo_open=True)
    d["resistance_nm"] = _number(args.resistance, "--resistance", lo=0.0)
    return d


def parse_sweep(args) -> dict:
    d = _parse_flex_common(args)
    d["speeds_deg_s"] = _float_list(args.speeds, "--speeds", lo=0.0, lo_open=True)
    d["resistances_nm"] = _float_list(args.resistances, "--resistances", lo=0.0)
    return d


def _flex_parts(inputs: dict, params, speed: float, resistance: float):
    import dataclasses

    from .movement import Field, FlexionPlan

    plan = FlexionPlan(speed_deg_s=speed, amplitude_deg=inputs["amplitude_deg"], start_deg=inputs["start_deg"])
    over = {k: inputs[k] for k in ("cocontraction_pct_mvc", "feedback") if inputs.get(k) is not None}
    ctl = dataclasses.replace(params.controller, **over)
    return plan, ctl, Field(inputs["field"], resistance)


def run_flex_inputs(inputs: dict, params, plant, *, detail_trial=-1):
    from .movement import run_flexion

    plan, ctl, field = _flex_parts(inputs, params, inputs["speed_deg_s"], inputs["resistance_nm"])
    t0 = time.perf_counter()
    r, per, res = run_flexion(params, plant, plan, ctl, field, trials=inputs["trials"], seed=inputs["seed"],
                              detail_trial=detail_trial)
    out = {"scenario": "flex", "seed": inputs["seed"], "trials": inputs["trials"],
           "speed_deg_s": plan.speed_deg_s, "amplitude_deg": plan.amplitude_deg, "start_deg": plan.start_deg,
           "resistance_nm": field.level, "field": field.kind, "feedback": ctl.feedback,
           "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "duration_s": plan.duration_s,
           "results": r, "per_trial": per, "wall_time_s": time.perf_counter() - t0}
    return out, res


def run_sweep_inputs(inputs: dict, params, plant, *, record=None):
    """All speed x resistance conditions, each its own batch.  On Ctrl-C, returns the
    finished conditions with "partial": true.  record: optional (speed, resistance)
    to keep that condition's run for a recording (returned second)."""
    from .movement import run_flexion

    speeds, levels = inputs["speeds_deg_s"], inputs["resistances_nm"]
    parts = {(s, r): _flex_parts(inputs, params, s, r) for s in speeds for r in levels}
    for plan, _, _ in parts.values():
        plan.validate(plant)
    conds = list(parts)
    total_sim = sum(parts[c][0].duration_s for c in conds)
    done_sim = 0.0
    t0 = time.perf_counter()
    conditions, kept, partial = [], None, False
    try:
        for n, (s, lev) in enumerate(conds):
            plan, ctl, field = parts[(s, lev)]
            keep = record is not None and (s, lev) == tuple(record)
            r, _, res = run_flexion(params, plant, plan, ctl, field, trials=inputs["trials"],
                                    seed=inputs["seed"], condition=n, detail_trial=0 if keep else -1)
            if keep:
                kept = res
            conditions.append({"speed_deg_s": s, "resistance_nm": lev, "results": r})
            done_sim += plan.duration_s
            el = time.perf_counter() - t0
            _log(f"sweep: {n + 1}/{len(conds)} conditions ({s:g} deg/s, {lev:g} N m) done, "
                 f"{el:.0f} s elapsed, ~{el / done_sim * (total_sim - done_sim):.0f} s left")
    except KeyboardInterrupt:
        partial = True
        _log(f"sweep: interrupted after {len(conditions)} of {len(conds)} conditions; keeping those")
    out = {"scenario": "sweep", "seed": inputs["seed"], "trials": inputs["trials"], "speeds_deg_s": speeds,
           "resistances_nm": levels, "field": inputs["field"], "feedback": parts[conds[0]][1].feedback,
           "amplitude_deg": inputs["amplitude_deg"], "start_deg": inputs["start_deg"],
           "cocontraction_pct_mvc": parts[conds[0]][1].cocontraction_pct_mvc, "partial": partial,
           "conditions": conditions, "wall_time_s": time.perf_counter() - t0}
    return out, kept


FLEX_HEADER = (f"{'speed':>8} {'resist':>8} {'field':>9} {'CV speed (%)':>15} {'speed':>7} {'pk/s':>6} "
               f"{'SPARC':>7} {'LDLJ':>7} {'err':>7} {'F_flex':>8} {'%MVC':>6}\n"
               f"{'(deg/s)':>8} {'(N m)':>8} {'':>9} {'mean +- SD':>15} {'(deg/s)':>7} {'':>6} "
               f"{'':>7} {'':>7} {'(deg)':>7} {'(N)':>8} {'':>6}")


def _print_flex(speed, res_nm, field, r):
    print(f"{speed:8.2f} {res_nm:8.2f} {field:>9} "
          f"{r['cv_speed_pct']['mean']:7.2f} +- {r['cv_speed_pct']['sd']:5.2f} "
          f"{r['mean_speed_deg_s']['mean']:7.2f} {r['speed_peaks_per_s']['mean']:6.2f} "
          f"{r['sparc']['mean']:7.2f} {r['ldlj']['mean']:7.2f} {r['final_angle_error_deg']['mean']:7.2f} "
          f"{r['mean_flexor_force_n']['mean']:8.1f} {r['mean_flexor_mvc_pct']['mean']:6.2f}")


def _print_scenario(out: dict) -> None:
    if out["scenario"] == "isometric":
        _print_isometric(out)
    elif out["scenario"] == "flex":
        print(f"slow flexion: {out['start_deg']:g} -> {out['start_deg'] + out['amplitude_deg']:g} deg at "
              f"{out['speed_deg_s']:g} deg/s, {out['trials']} trials ({out['duration_s']:.1f} s each), "
              f"feedback {'on' if out['feedback'] else 'off'}, co-contraction "
              f"{out['cocontraction_pct_mvc']:g} %MVC; measures over the last 3 s at constant speed")
        print(FLEX_HEADER)
        _print_flex(out["speed_deg_s"], out["resistance_nm"], out["field"], out["results"])
    else:
        print(FLEX_HEADER)
        for c in out["conditions"]:
            _print_flex(c["speed_deg_s"], c["resistance_nm"], out["field"], c["results"])


# --- recordings (viz/, imported only when asked for) --------------------------------------
def _parse_record(args, n_trials: int):
    """(path, spawn, detail, trial) of the requested recording, or None."""
    path = _out_path(getattr(args, "rrd", None), "--rrd")
    spawn = bool(getattr(args, "spawn", False))
    if path is None and not spawn:
        return None
    if args.detail not in ("full", "summary"):
        raise UsageError(f"--detail {args.detail!r} must be full or summary")
    trial = _index(args.trial, "--trial")
    if trial >= n_trials:
        raise UsageError(f"--trial {args.trial!r} must be < {n_trials} (the run's number of trials)")
    return path, spawn, args.detail, trial


def _record(rec, *, scenario, res, plant, mvc_force_n, info, plan=None):
    from viz.record import write_recording

    path, spawn, detail, trial = rec
    t0 = time.perf_counter()
    write_recording(path, scenario=scenario, res=res, trial=trial, plant=plant, mvc_force_n=mvc_force_n,
                    info=info, plan=plan, detail=detail, spawn=spawn)
    if path:
        print(f"wrote {path} (trial {trial}, {detail} detail, {time.perf_counter() - t0:.1f} s to log); "
              f"open it with: neuroelbow view {path}")


# --- commands -----------------------------------------------------------------------------
def _write_outputs(out, args):
    from .io import write_json_atomic

    jpath = getattr(args, "json_path", None)
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")


def cmd_isometric(args) -> int:
    inputs = parse_isometric(args)
    args.json_path = _out_path(args.json, "--json")
    ppath = _out_path(args.plot, "--plot")
    nlev = len(inputs["excitation"] or inputs["target_mvc_pct"])
    rec = _parse_record(args, nlev * inputs["trials"])
    params, plant = _model(args.params, args.mjcf)
    out, res = run_isometric_inputs(inputs, params, plant, detail_trial=rec[3] if rec else -1)
    out.update(inputs=inputs, **_meta(params, args.mjcf))
    _print_isometric(out)
    _write_outputs(out, args)
    if rec:
        _record(rec, scenario="isometric", res=res, plant=plant, mvc_force_n=out["mvc_force_n"], info=out)
    if ppath:
        from viz.plots import plot_fig3

        plot_fig3(out, ppath)
        print(f"wrote {ppath}")
    return 0


def _flex_mvc(params, plant) -> float:
    from .movement import inverse_table

    return inverse_table(params, plant)[2]


def cmd_flex(args) -> int:
    inputs = parse_flex(args)
    args.json_path = _out_path(args.json, "--json")
    rec = _parse_record(args, inputs["trials"])
    params, plant = _model(args.params, args.mjcf)
    out, res = run_flex_inputs(inputs, params, plant, detail_trial=rec[3] if rec else -1)
    out.update(inputs=inputs, **_meta(params, args.mjcf))
    _print_scenario(out)
    _write_outputs(out, args)
    if rec:
        plan = _flex_parts(inputs, params, inputs["speed_deg_s"], inputs["resistance_nm"])[0]
        info = {k: v for k, v in out.items() if k != "per_trial"}
        _record(rec, scenario="flex", res=res, plant=plant, mvc_force_n=_flex_mvc(params, plant), info=info,
                plan=plan)
    return 0


def cmd_sweep(args) -> int:
    inputs = parse_sweep(args)
    args.json_path = _out_path(args.json, "--json")
    ppath = _out_path(args.plot, "--plot")
    rec = _parse_record(args, inputs["trials"])
    cond = None
    if rec:
        cond = (inputs["speeds_deg_s"][0], inputs["resistances_nm"][0])
        if args.rrd_condition is not None:
            cond = tuple(_float_list(args.rrd_condition, "--rrd-condition", lo=0.0))
            if len(cond) != 2 or cond[0] not in inputs["speeds_deg_s"] or cond[1] not in inputs["resistances_nm"]:
                raise UsageError(f"--rrd-condition {args.rrd_condition!r} must be SPEED,RESISTANCE from "
                                 f"--speeds and --resistances")
        if rec[3] != 0:
            raise UsageError("sweep records trial 0 of the chosen condition; --trial is not used")
    params, plant = _model(args.params, args.mjcf)
    out, kept = run_sweep_inputs(inputs, params, plant, record=cond)
    out.update(inputs=inputs, **_meta(params, args.mjcf))
    _print_scenario(out)
    _write_outputs(out, args)
    if rec and kept is not None:
        plan = _flex_parts(inputs, params, *cond)[0]
        info = {k: v for k, v in out.items() if k != "conditions"}
        info["recorded_condition"] = next(c for c in out["conditions"]
                                          if (c["speed_deg_s"], c["resistance_nm"]) == cond)
        _record(rec, scenario="sweep", res=kept, plant=plant, mvc_force_n=_flex_mvc(params, plant), info=info,
                plan=plan)
    if ppath and out["conditions"]:
        from viz.plots import plot_sweep

        plot_sweep(out, ppath)
        print(f"wrote {ppath}")
    return 130 if out["partial"] else 0


RUNNERS = {"isometric": run_isometric_inputs, "flex": run_flex_inputs, "sweep": run_sweep_inputs}
# keys that legitimately differ between a run and its replay
_VOLATILE = {"wall_time_s"}


def _diff(a, b, path="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in _VOLATILE:
                continue
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'the file' if k in a else 'the replay'}")
            else:
                out += _diff(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} entries vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def cmd_replay(args) -> int:
    from .io import write_json_atomic
    from .params import ModelParams, ParameterError

    p = Path(args.file)
    if not p.is_file():
        raise UsageError(f"replay: file {args.file!r} does not exist")
    try:
        old = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"replay: {args.file!r} is not a neuroelbow result JSON ({e.__class__.__name__})") from None
    if not isinstance(old, dict) or old.get("scenario") not in RUNNERS or "inputs" not in old or "params" not in old:
        raise UsageError(f"replay: {args.file!r} has no scenario/inputs/params of a neuroelbow "
                         f"isometric, flex or sweep result")
    try:
        params = ModelParams.from_dict(old["params"])
    except ParameterError as e:
        raise UsageError(f"replay: {args.file!r}: {e}") from None
    params, plant = _model(mjcf=old.get("mjcf"), params=params)
    if old.get("version") != __version__:
        _log(f"replay: the file was written by neuroelbow {old.get('version')}, this is {__version__}")
    new, _ = RUNNERS[old["scenario"]](old["inputs"], params, plant)
    new.update(inputs=old["inputs"], **_meta(params, old.get("mjcf")))
    _print_scenario(new)
    # compare through JSON so both sides have the same types (tuples -> lists etc.)
    diffs = _diff(json.loads(json.dumps(old)), json.loads(json.dumps(new)))
    if args.json:
        write_json_atomic(_out_path(args.json, "--json"), new)
    if diffs:
        print(f"replay DIFFERS from {args.file} in {len(diffs)} value(s); first: {diffs[0]}")
        return 1
    print(f"replay identical to {args.file} (every number, bit for bit)")
    return 0


RRD_MAGIC = b"RRF2"


def check_rrd(path: str) -> Path:
    """The path of a readable rerun recording, or a UsageError naming what is wrong."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"view: recording {path!r} does not exist")
    if not p.is_file():
        raise UsageError(f"view: {path!r} is not a file")
    try:
        with p.open("rb") as f:
            head = f.read(4)
    except OSError as e:
        raise UsageError(f"view: recording {path!r} cannot be read ({e.strerror})") from None
    if head != RRD_MAGIC:
        raise UsageError(f"view: {path!r} is not a rerun recording (.rrd files start with {RRD_MAGIC!r})")
    return p


def cmd_view(args) -> int:
    p = check_rrd(args.file)
    from viz.record import open_recording  # the viewer shipped with the installed rerun-sdk

    return open_recording(p, wait=True).returncode or 0


def cmd_demo(args) -> int:
    from .io import write_json_atomic

    _parse_record(args, 10)  # check --rrd before the long part
    outdir = Path(args.out)
    if outdir.exists() and not outdir.is_dir():
        raise UsageError(f"--out {args.out!r} exists and is not a directory")
    outdir.mkdir(parents=True, exist_ok=True)
    params, plant = _model()
    t0 = time.perf_counter()
    print("neuroelbow demo: the paper's isometric experiment at low force (Fig. 3)")
    iso_in = {"excitation": None, "target_mvc_pct": [2.0, 5.0, 10.0, 20.0, 40.0], "trials": 20,
              "duration_s": 3.0, "discard_s": 1.0, "seed": 0}
    iso, _ = run_isometric_inputs(iso_in, params, plant)
    iso.update(inputs=iso_in, **_meta(params, None))
    _print_isometric(iso)
    written = [write_json_atomic(outdir / "isometric.json", iso)]
    print("\nslow flexion 40 -> 80 deg at 5 deg/s against 1 N m constant resistance, 10 trials")
    flex_in = {"amplitude_deg": 40.0, "start_deg": 40.0, "field": "constant", "cocontraction_pct_mvc": None,
               "feedback": None, "trials": 10, "seed": 0, "speed_deg_s": 5.0, "resistance_nm": 1.0}
    rec = _parse_record(args, flex_in["trials"])
    flex, fres = run_flex_inputs(flex_in, params, plant, detail_trial=0 if rec else -1)
    flex.update(inputs=flex_in, **_meta(params, None))
    _print_scenario(flex)
    written.append(write_json_atomic(outdir / "flex.json", flex))
    if rec:
        plan = _flex_parts(flex_in, params, 5.0, 1.0)[0]
        _record(rec, scenario="flex", res=fres, plant=plant, mvc_force_n=_flex_mvc(params, plant),
                info={k: v for k, v in flex.items() if k != "per_trial"}, plan=plan)
    from viz.plots import plot_fig3

    plot_fig3(iso, outdir / "fig3.png")
    written.append(outdir / "fig3.png")
    print(f"\ndone in {time.perf_counter() - t0:.1f} s; outputs:")
    for w in written:
        print(f"  {w.resolve()}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    from .io import write_json_atomic

    jpath = _out_path(args.json, "--json")
    out = run_bench(log=print, cold=not args.no_cold)
    from viz.record import time_logging  # the recording layer sits above the core

    g = time_logging()
    out.update({f"g_{k}": v for k, v in g.items()})
    print(f"(g) one 20 s slow flexion: simulate (with per-unit detail) {g['simulate_s']:.3f} s; log it to .rrd "
          f"at full detail {g['log_full_s']:.3f} s ({g['rrd_full_mb']:.0f} MB), summary {g['log_summary_s']:.3f} s "
          f"({g['rrd_summary_mb']:.0f} MB)")
    out["version"] = __version__
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")
    return 0


def cmd_params(args) -> int:
    from .params import ModelParams, describe

    params = load_params_file(args.params) if args.params else ModelParams()
    rows = describe(params)
    w = max(len(r[0]) for r in rows)
    print(f"{'name':<{w}}  {'value':>10} {'unit':<16} source")
    for name, value, unit, source in rows:
        print(f"{name:<{w}}  {value!s:>10} {unit:<16} {source}")
    print("\nOverride any of these with --params FILE.toml, e.g.\n  [muscle]\n  tau_act_s = 0.05\n"
          "  [controller]\n  delay_s = 0.15")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit status 2), like every other error."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"neuroelbow: error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="neuroelbow", description="neuroelbow: force and movement "
                                "variability of slow elbow movements (motor-unit pools, Hill muscles, MuJoCo)")
    p.add_argument("--version", action="version", version=f"neuroelbow {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def rrd_opts(sp, trial=True):
        sp.add_argument("--rrd", help="write a rerun recording of one trial here (open with `neuroelbow view`)")
        sp.add_argument("--spawn", action="store_true", help="stream the recording to a live rerun viewer")
        sp.add_argument("--detail", default="full", help="full (every motor unit) or summary (default full)")
        sp.add_argument("--trial", default="0", help=argparse.SUPPRESS if not trial else
                        "which trial to record, counted over all levels (default 0)")

    def model_opts(sp):
        sp.add_argument("--params", help="TOML file (or result JSON) overriding model parameters; "
                        "names as `neuroelbow params` prints them")
        sp.add_argument("--mjcf", help="a forearm MJCF of your own (default: the packaged one)")

    iso = sub.add_parser("isometric", help="the paper's isometric experiment (Fig. 3)")
    iso.add_argument("--excitation", help="levels as excitations E in [0, 100], e.g. 2,5,10")
    iso.add_argument("--target-mvc", help="levels as target %%MVC in (0, 100), e.g. 2,5,10")
    iso.add_argument("--trials", default="20", help="trials per level (default 20)")
    iso.add_argument("--duration", default="3", help="trial duration in s (default 3)")
    iso.add_argument("--discard", default="1", help="initial part dropped, in s (default 1)")
    iso.add_argument("--seed", default="0", help="the run's seed (default 0)")
    iso.add_argument("--json", help="write results as JSON here")
    iso.add_argument("--plot", help="write the Fig. 3 PNG here")
    model_opts(iso)
    rrd_opts(iso)
    iso.set_defaults(func=cmd_isometric)

    def flex_common(sp):
        sp.add_argument("--amplitude", default="40", help="flexion amplitude in deg (default 40)")
        sp.add_argument("--start", default="40", help="start angle in deg of flexion (default 40)")
        sp.add_argument("--field", default="constant", help="resistive field: constant|viscous|none (default constant)")
        sp.add_argument("--cocontraction", help="co-contraction in %%MVC (default: controller.cocontraction_pct_mvc = 2)")
        sp.add_argument("--feedback", help="delayed feedback on|off (default: controller.feedback = on)")
        sp.add_argument("--trials", default="10", help="trials per condition (default 10)")
        sp.add_argument("--seed", default="0", help="the run's seed (default 0)")
        sp.add_argument("--json", help="write results as JSON here")
        model_opts(sp)

    flex = sub.add_parser("flex", help="slow elbow flexion at constant target speed")
    flex.add_argument("--speed", default="5", help="target speed in deg/s (default 5)")
    flex.add_argument("--resistance", default="0", help="field level: N m (constant) or N m s/rad (viscous)")
    flex_common(flex)
    rrd_opts(flex)
    flex.set_defaults(func=cmd_flex)

    sweep = sub.add_parser("sweep", help="slow flexion over speeds x resistances")
    sweep.add_argument("--speeds", default="5,10", help="target speeds in deg/s (default 5,10)")
    sweep.add_argument("--resistances", default="0,0.5,1,2,4", help="field levels (default 0,0.5,1,2,4)")
    sweep.add_argument("--plot", help="write CV of speed vs resistance as PNG here")
    flex_common(sweep)
    rrd_opts(sweep, trial=False)
    sweep.add_argument("--rrd-condition", help="SPEED,RESISTANCE of the condition to record (default: the first)")
    sweep.set_defaults(func=cmd_sweep)

    rep = sub.add_parser("replay", help="re-run a result JSON and check the numbers are identical")
    rep.add_argument("file", help="a JSON written by isometric, flex or sweep --json")
    rep.add_argument("--json", help="write the replay's results here")
    rep.set_defaults(func=cmd_replay)

    view = sub.add_parser("view", help="open a saved .rrd recording in rerun's viewer")
    view.add_argument("file", help="a recording written with --rrd")
    view.set_defaults(func=cmd_view)

    demo = sub.add_parser("demo", help="the main job: isometric Fig. 3 and a slow flexion, headless")
    demo.add_argument("--out", default="neuroelbow-demo", help="output directory (default ./neuroelbow-demo)")
    rrd_opts(demo, trial=False)
    demo.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="speed against this machine's floor")
    bench.add_argument("--json", help="write the numbers as JSON here")
    bench.add_argument("--no-cold", action="store_true", help="skip the cold/warm start subprocesses")
    bench.set_defaults(func=cmd_bench)

    prm = sub.add_parser("params", help="print every default parameter with unit and source")
    prm.add_argument("--params", help="show the values after applying this TOML file")
    prm.set_defaults(func=cmd_params)
    return p


def main(argv=None) -> int:
    from .engine import SimulationError
    from .params import ParameterError
    from .plant import MJCFError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ParameterError, MJCFError, SimulationError) as e:
        print(f"neuroelbow: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # a file or directory the user named (permissions, full disk, ...)
        where = f" {e.filename!r}" if getattr(e, "filename", None) else ""
        print(f"neuroelbow: error:{where} {e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("neuroelbow: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
