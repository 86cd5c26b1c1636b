"""The `neuroelbow` command line."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from . import __version__

EXIT_USAGE = 2


class UsageError(Exception):
    """A bad value a user typed; printed as one line, exit status 2."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _float_list(text: str, name: str, *, lo=None, hi=None, lo_open=False, hi_open=False) -> list[float]:
    parts = [p.strip() for p in str(text).split(",")]
    if not text.strip() or any(p == "" for p in parts):
        raise UsageError(f"{name} {text!r} is not a comma-separated list of numbers (e.g. 2,5,10)")
    out = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise UsageError(f"{name} {text!r}: {p!r} is not a number") from None
        if not math.isfinite(v):
            raise UsageError(f"{name} {text!r}: {p!r} is not a finite number")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise UsageError(f"{name} {p!r} must be {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and (v >= hi if hi_open else v > hi):
            raise UsageError(f"{name} {p!r} must be {'<' if hi_open else '<='} {hi:g}")
        out.append(v)
    return out


def _positive_int(text: str, name: str) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"{name} {text!r} is not an integer") from None
    if v < 1:
        raise UsageError(f"{name} {text!r} must be a positive integer")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"--seed {text!r} is not a non-negative integer") from None
    if v < 0:
        raise UsageError(f"--seed {text!r} must be a non-negative integer")
    return v


def _number(text: str, name: str, *, lo=None, lo_open=False) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"{name} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise UsageError(f"{name} {text!r} is not a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise UsageError(f"{name} {text!r} must be {'>' if lo_open else '>='} {lo:g}")
    return v


def _load_model(args):
    from .params import ModelParams
    from .plant import Plant

    params = ModelParams()
    plant = Plant.load(params.plant, path=getattr(args, "mjcf", None))
    return params, plant


def _out_path(text: str | None, name: str):
    if text is None:
        return None
    p = Path(text)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{name} {text!r}: directory {str(parent)!r} does not exist")
    return p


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


def cmd_isometric(args) -> int:
    from .io import write_json_atomic
    from .isometric import IsometricProtocol, run_isometric

    if (args.excitation is None) == (args.target_mvc is None):
        raise UsageError("give exactly one of --excitation or --target-mvc")
    exc = tgt = None
    if args.excitation is not None:
        exc = _float_list(args.excitation, "--excitation", lo=0.0, hi=100.0)
    else:
        tgt = _float_list(args.target_mvc, "--target-mvc", lo=0.0, hi=100.0, lo_open=True, hi_open=True)
    trials = _positive_int(args.trials, "--trials")
    duration = _number(args.duration, "--duration", lo=0.0, lo_open=True)
    discard = _number(args.discard, "--discard", lo=0.0)
    if discard >= duration:
        raise UsageError(f"--discard {args.discard!r} s must be less than --duration {args.duration!r} s")
    seed = _seed(args.seed)
    jpath = _out_path(args.json, "--json")
    ppath = _out_path(args.plot, "--plot")
    params, plant = _load_model(args)
    protocol = IsometricProtocol(trials=trials, duration_s=duration, discard_s=discard)
    t0 = time.perf_counter()
    _log(f"isometric: {len(exc or tgt)} level(s) x {trials} trials x {duration:g} s, seed {seed}")
    out, _ = run_isometric(params, plant, excitations=exc, target_mvc_pct=tgt, protocol=protocol,
                           seed=seed, log=_log)
    out["wall_time_s"] = time.perf_counter() - t0
    out["version"] = __version__
    out["params"] = params.to_dict()
    _print_isometric(out)
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")
    if ppath:
        from viz.plots import plot_fig3

        plot_fig3(out, ppath)
        print(f"wrote {ppath}")
    return 0


def cmd_demo(args) -> int:
    from .io import write_json_atomic
    from .isometric import IsometricProtocol, run_isometric

    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    params, plant = _load_model(args)
    t0 = time.perf_counter()
    print("neuroelbow demo: the paper's isometric experiment at low force (Fig. 3)")
    protocol = IsometricProtocol(trials=20, duration_s=3.0, discard_s=1.0)
    out, _ = run_isometric(params, plant, target_mvc_pct=[2, 5, 10, 20, 40], protocol=protocol,
                           seed=0, log=_log)
    out["version"] = __version__
    out["params"] = params.to_dict()
    _print_isometric(out)
    written = [write_json_atomic(outdir / "isometric.json", out)]
    from .movement import Controller, Field, FlexionPlan, run_flexion

    print("\nslow flexion 40 -> 80 deg at 5 deg/s against 1 N m constant resistance, 10 trials")
    plan, ctl, field = FlexionPlan(speed_deg_s=5.0), Controller(), Field("constant", 1.0)
    r, per, _ = run_flexion(params, plant, plan, ctl, field, trials=10, seed=0)
    print(FLEX_HEADER)
    _print_flex(5.0, 1.0, "constant", r)
    written.append(write_json_atomic(outdir / "flex.json", _flex_json(
        seed=0, trials=10, plan=plan, field=field, ctl=ctl, results=r, per_trial=per, params=params)))
    from viz.plots import plot_fig3

    plot_fig3(out, outdir / "fig3.png")
    written.append(outdir / "fig3.png")
    print(f"\ndone in {time.perf_counter() - t0:.1f} s; outputs:")
    for w in written:
        print(f"  {w.resolve()}")
    return 0


def _flex_setup(args):
    from .movement import Controller, Field, FlexionPlan

    if args.field not in ("none", "constant", "viscous"):
        raise UsageError(f"--field {args.field!r} is unknown; allowed: constant, viscous, none")
    if args.feedback not in ("on", "off"):
        raise UsageError(f"--feedback {args.feedback!r} must be on or off")
    plan_kw = dict(start_deg=_number(args.start, "--start"), amplitude_deg=_number(args.amplitude, "--amplitude"))
    cc = _number(args.cocontraction, "--cocontraction", lo=0.0)
    if cc >= 100:
        raise UsageError(f"--cocontraction {args.cocontraction!r} %MVC must be < 100")
    ctl = Controller(cocontraction_pct_mvc=cc, feedback=args.feedback == "on")
    common = dict(trials=_positive_int(args.trials, "--trials"), seed=_seed(args.seed),
                  jpath=_out_path(args.json, "--json"))
    return plan_kw, ctl, common, FlexionPlan, Field


def _flex_json(*, seed, trials, plan, field, ctl, results, per_trial, params, **extra) -> dict:
    """The flex scenario's JSON (the shape issue 3 fixes), plus run metadata."""
    return {"scenario": "flex", "seed": seed, "trials": trials, "speed_deg_s": plan.speed_deg_s,
            "amplitude_deg": plan.amplitude_deg, "start_deg": plan.start_deg,
            "resistance_nm": field.level, "field": field.kind, "feedback": ctl.feedback,
            "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "results": results,
            "per_trial": per_trial, **extra, "version": __version__, "params": params.to_dict()}


def _print_flex(speed, res_nm, field, r):
    print(f"{speed:8.2f} {res_nm:8.2f} {field:>9} "
          f"{r['cv_speed_pct']['mean']:7.2f} +- {r['cv_speed_pct']['sd']:5.2f} "
          f"{r['mean_speed_deg_s']['mean']:7.2f} {r['speed_peaks_per_s']['mean']:6.2f} "
          f"{r['sparc']['mean']:7.2f} {r['ldlj']['mean']:7.2f} {r['final_angle_error_deg']['mean']:7.2f} "
          f"{r['mean_flexor_force_n']['mean']:8.1f} {r['mean_flexor_mvc_pct']['mean']:6.2f}")


FLEX_HEADER = (f"{'speed':>8} {'resist':>8} {'field':>9} {'CV speed (%)':>15} {'speed':>7} {'pk/s':>6} "
               f"{'SPARC':>7} {'LDLJ':>7} {'err':>7} {'F_flex':>8} {'%MVC':>6}\n"
               f"{'(deg/s)':>8} {'(N m)':>8} {'':>9} {'mean +- SD':>15} {'(deg/s)':>7} {'':>6} "
               f"{'':>7} {'':>7} {'(deg)':>7} {'(N)':>8} {'':>6}")


def cmd_flex(args) -> int:
    from .io import write_json_atomic
    from .movement import run_flexion

    plan_kw, ctl, common, FlexionPlan, Field = _flex_setup(args)
    speed = _number(args.speed, "--speed", lo=0.0, lo_open=True)
    level = _number(args.resistance, "--resistance", lo=0.0)
    trials, seed, jpath = common["trials"], common["seed"], common["jpath"]
    params, plant = _load_model(args)
    plan = FlexionPlan(speed_deg_s=speed, **plan_kw)
    field = Field(args.field, level)
    t0 = time.perf_counter()
    r, per, _ = run_flexion(params, plant, plan, ctl, field, trials=trials, seed=seed)
    print(f"slow flexion: {plan.start_deg:g} -> {plan.start_deg + plan.amplitude_deg:g} deg at "
          f"{speed:g} deg/s, {trials} trials ({plan.duration_s:.1f} s each), feedback {args.feedback}, "
          f"co-contraction {ctl.cocontraction_pct_mvc:g} %MVC; measures over the last 3 s at constant speed")
    print(FLEX_HEADER)
    _print_flex(speed, level, args.field, r)
    out = _flex_json(seed=seed, trials=trials, plan=plan, field=field, ctl=ctl, results=r, per_trial=per,
                     params=params, wall_time_s=time.perf_counter() - t0)
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")
    return 0


def cmd_sweep(args) -> int:
    from .io import write_json_atomic
    from .movement import run_flexion

    plan_kw, ctl, common, FlexionPlan, Field = _flex_setup(args)
    speeds = _float_list(args.speeds, "--speeds", lo=0.0, lo_open=True)
    levels = _float_list(args.resistances, "--resistances", lo=0.0)
    trials, seed, jpath = common["trials"], common["seed"], common["jpath"]
    ppath = _out_path(args.plot, "--plot")
    params, plant = _load_model(args)
    plans = [FlexionPlan(speed_deg_s=s, **plan_kw) for s in speeds]
    for p in plans:
        p.validate(plant)
    conds = [(i, j) for i in range(len(speeds)) for j in range(len(levels))]
    total_sim = sum(plans[i].duration_s for i, _ in conds)
    done_sim = 0.0
    t0 = time.perf_counter()
    conditions = []
    partial = False
    try:
        for n, (i, j) in enumerate(conds):
            r, _, _ = run_flexion(params, plant, plans[i], ctl, Field(args.field, levels[j]), trials=trials,
                                  seed=seed, condition=n)
            conditions.append({"speed_deg_s": speeds[i], "resistance_nm": levels[j], "results": r})
            done_sim += plans[i].duration_s
            el = time.perf_counter() - t0
            left = el / done_sim * (total_sim - done_sim)
            _log(f"sweep: {n + 1}/{len(conds)} conditions ({speeds[i]:g} deg/s, {levels[j]:g} N m) "
                 f"done, {el:.0f} s elapsed, ~{left:.0f} s left")
    except KeyboardInterrupt:
        partial = True
        _log(f"sweep: interrupted after {len(conditions)} of {len(conds)} conditions; writing those")
    print(FLEX_HEADER)
    for c in conditions:
        _print_flex(c["speed_deg_s"], c["resistance_nm"], args.field, c["results"])
    out = {"scenario": "sweep", "seed": seed, "trials": trials, "speeds_deg_s": speeds,
           "resistances_nm": levels, "field": args.field, "feedback": args.feedback == "on",
           "amplitude_deg": plan_kw["amplitude_deg"], "start_deg": plan_kw["start_deg"],
           "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "partial": partial,
           "conditions": conditions, "wall_time_s": time.perf_counter() - t0, "version": __version__,
           "params": params.to_dict()}
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")
    if ppath and conditions:
        from viz.plots import plot_sweep

        plot_sweep(out, ppath)
        print(f"wrote {ppath}")
    return 130 if partial else 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    from .io import write_json_atomic

    jpath = _out_path(args.json, "--json")
    out = run_bench(log=print, cold=not args.no_cold)
    out["version"] = __version__
    if jpath:
        write_json_atomic(jpath, out)
        print(f"wrote {jpath}")
    return 0


def cmd_params(args) -> int:
    from .params import describe

    rows = describe()
    w = max(len(r[0]) for r in rows)
    for name, value, unit, source in rows:
        print(f"{name:<{w}}  {value!s:>10} {unit:<16} {source}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="neuroelbow", description=__doc__)
    p.add_argument("--version", action="version", version=f"neuroelbow {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    iso = sub.add_parser("isometric", help="the paper's isometric experiment (Fig. 3)")
    iso.add_argument("--excitation", help="levels as excitations E in [0, 100], e.g. 2,5,10")
    iso.add_argument("--target-mvc", help="levels as target %%MVC in (0, 100), e.g. 2,5,10")
    iso.add_argument("--trials", default="20", help="trials per level (default 20)")
    iso.add_argument("--duration", default="3", help="trial duration in s (default 3)")
    iso.add_argument("--discard", default="1", help="initial part dropped, in s (default 1)")
    iso.add_argument("--seed", default="0", help="the run's seed (default 0)")
    iso.add_argument("--json", help="write results as JSON here")
    iso.add_argument("--plot", help="write the Fig. 3 PNG here")
    iso.set_defaults(func=cmd_isometric)

    demo = sub.add_parser("demo", help="the main job: isometric Fig. 3 at low force, headless")
    demo.add_argument("--out", default="neuroelbow-demo", help="output directory (default ./neuroelbow-demo)")
    demo.set_defaults(func=cmd_demo)

    def flex_common(sp):
        sp.add_argument("--amplitude", default="40", help="flexion amplitude in deg (default 40)")
        sp.add_argument("--start", default="40", help="start angle in deg of flexion (default 40)")
        sp.add_argument("--field", default="constant", help="resistive field: constant|viscous|none (default constant)")
        sp.add_argument("--cocontraction", default="2", help="co-contraction in %%MVC (default 2)")
        sp.add_argument("--feedback", default="on", help="delayed feedback on|off (default on)")
        sp.add_argument("--trials", default="10", help="trials per condition (default 10)")
        sp.add_argument("--seed", default="0", help="the run's seed (default 0)")
        sp.add_argument("--json", help="write results as JSON here")

    flex = sub.add_parser("flex", help="slow elbow flexion at constant target speed")
    flex.add_argument("--speed", default="5", help="target speed in deg/s (default 5)")
    flex.add_argument("--resistance", default="0", help="field level: N m (constant) or N m s/rad (viscous)")
    flex_common(flex)
    flex.set_defaults(func=cmd_flex)

    sweep = sub.add_parser("sweep", help="slow flexion over speeds x resistances")
    sweep.add_argument("--speeds", default="5,10", help="target speeds in deg/s (default 5,10)")
    sweep.add_argument("--resistances", default="0,0.5,1,2,4", help="field levels (default 0,0.5,1,2,4)")
    sweep.add_argument("--plot", help="write CV of speed vs resistance as PNG here")
    flex_common(sweep)
    sweep.set_defaults(func=cmd_sweep)

    bench = sub.add_parser("bench", help="speed against this machine's floor")
    bench.add_argument("--json", help="write the numbers as JSON here")
    bench.add_argument("--no-cold", action="store_true", help="skip the cold/warm start subprocesses")
    bench.set_defaults(func=cmd_bench)

    prm = sub.add_parser("params", help="print every default parameter with unit and source")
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
    except (UsageError, ParameterError, MJCFError, SimulationError, FileNotFoundError,
            PermissionError, IsADirectoryError) as e:
        print(f"neuroelbow: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("neuroelbow: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
