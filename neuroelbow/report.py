"""Tables for the terminal: every number with its unit, mean +- SD across trials
(SD shown as "n/a" where it is undefined: a single trial)."""

from __future__ import annotations

__all__ = ["print_result", "isometric_table", "flex_table"]


def _sd(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def _pm(d: dict, w: int, p: int, ws: int, ps: int) -> str:
    if d["mean"] is None:  # undefined for every trial (e.g. a CV where the arm did not track)
        return f"{'n/a':>{w}} +- {'n/a':>{ws}}"
    return f"{d['mean']:{w}.{p}f} +- {_sd(d['sd'], f'{ws}.{ps}f'):>{ws}}"


def isometric_table(run: dict) -> str:
    lines = [f"MVC force: {run['mvc_force_n']:.1f} N   ({run['trials']} trials x {run['duration_s']:g} s, "
             f"first {run['discard_s']:g} s discarded; mean +- SD across trials)",
             f"{'level':>14} {'%MVC':>7} {'mean force (N)':>18} {'SD (N)':>16} {'CV (%)':>14} "
             f"{'CV zeroed (%)':>14} {'torque (N m)':>14}"]
    for lv in run["levels"]:
        tag = (f"{lv['target_mvc_pct']:g} %MVC" if lv["target_mvc_pct"] is not None
               else f"E = {lv['excitation']:g}")
        lines.append(f"{tag:>14} {lv['mean_force_mvc_pct']:7.2f} {_pm(lv['mean_force_n'], 10, 2, 5, 2)} "
                     f"{_pm(lv['sd_force_n'], 8, 3, 5, 3)} {_pm(lv['cv_force_pct'], 6, 2, 4, 2)} "
                     + (f"{_pm(lv['cv_force_zeroed_pct'], 6, 2, 4, 2)} " if "cv_force_zeroed_pct" in lv
                        else f"{'':>14} ")
                     + f"{lv['joint_torque_nm']['mean']:14.3f}")
    if "resting_force_n" in run:
        lines.append(f"  CV by {run.get('cv_method', 'window')}"
                     + (f" ({run['segment_s']:g}-s linearly detrended segments, averaged)"
                        if run.get("cv_method") == "segments" else " (the whole kept window)")
                     + f"; CV zeroed: of the force above the resting baseline "
                       f"{run['resting_force_n']['mean']:.2f} N (the same trials at E = 0)")
    lines.append("  E = excitation (units of the recruitment thresholds); excitation used at each level: "
                 + ", ".join(f"{lv['excitation']:.3f}" for lv in run["levels"]))
    if any((lv.get("emg_rms") or {}).get("mean") is not None for lv in run["levels"]):
        def emg(lv, k, fmt, unit=""):  # '-' where undefined (a silent muscle, a window too short)
            v = (lv.get(k) or {}).get("mean")
            return "-" if v is None else f"{v:{fmt}}{unit}"

        lines.append("  flexor surface EMG (a.u.; docs/model.md#surface-emg), RMS / mean frequency / cancellation: "
                     + ", ".join(f"{emg(lv, 'emg_rms', '.3g')} / {emg(lv, 'emg_mean_frequency_hz', '.0f', ' Hz')} / "
                                 f"{emg(lv, 'emg_cancellation_pct', '.0f', ' %')}" for lv in run["levels"]))
    cal = run.get("calibration")
    if cal:
        lines.append(f"  %MVC calibration converged in {cal['iterations']} run(s), max error "
                     f"{cal['max_error_pct']:.3f} % of target (tolerance {cal['tolerance_pct']:g} %)")
        for st in cal.get("in_recruitment_step", []):
            lines.append(f"  {st['target_mvc_pct']:g} %MVC lies in a motor unit's recruitment step "
                         f"({st['step_mvc_pct'][0]:.3g} -> {st['step_mvc_pct'][1]:.3g} %MVC): the nearest level "
                         f"reached is kept, {st['error_pct']:+.2f} % off the target")
    return "\n".join(lines)


def _flex_header(level_unit: str) -> str:
    """The flexion table's header; level_unit: the unit of the field's level (N m for a
    load, N m s/rad for a viscous field, ...)."""
    return (f"{'speed':>8} {'level':>11} {'field':>9} {'CV speed (%)':>15} {'speed':>7} {'pk/s':>6} "
            f"{'SPARC':>7} {'LDLJ':>7} {'err':>7} {'F_flex':>8} {'%MVC':>6}\n"
            f"{'(deg/s)':>8} {'(' + level_unit + ')':>11} {'':>9} {'mean +- SD':>15} {'(deg/s)':>7} {'':>6} "
            f"{'':>7} {'':>7} {'(deg)':>7} {'(N)':>8} {'':>6}")


def _flex_row(speed, res_nm, field, r) -> str:
    return (f"{speed:8.2f} {res_nm:11.2f} {field:>9} {_pm(r['cv_speed_pct'], 7, 2, 5, 2)} "
            f"{r['mean_speed_deg_s']['mean']:7.2f} {r['speed_peaks_per_s']['mean']:6.2f} "
            f"{r['sparc']['mean']:7.2f} {r['ldlj']['mean']:7.2f} {r['final_angle_error_deg']['mean']:7.2f} "
            f"{r['mean_flexor_force_n']['mean']:8.1f} {r['mean_flexor_mvc_pct']['mean']:6.2f}")


def _f(d, fmt: str, scale: float = 1.0) -> str:
    """A {mean, sd} (or plain) value's mean, or n/a."""
    v = d["mean"] if isinstance(d, dict) else d
    return "n/a" if v is None else format(scale * v, fmt)


def _measure_lines(label: str, r: dict) -> list[str]:
    """The issue-20 measures of one condition, under its row (absent in results
    written before them)."""
    if "sd_speed_deg_s" not in r:
        return []
    bands = r.get("speed_band_power_pct", {})
    sp = r.get("spectra", {})
    lines = [f"  {label} SD of speed {_f(r['sd_speed_deg_s'], '.2f')} +- {_sd(r['sd_speed_deg_s']['sd'], '.2f')} "
             f"deg/s; reversals {_f(r['reversal_fraction'], '.1f', 100)} % of the window; peaks/s "
             f"(prominence 1 SD of the trial's speed) {_f(r['speed_peaks_per_s_sd'], '.2f')}, (10 % of the target) "
             f"{_f(r['speed_peaks_per_s'], '.2f')}; accel peak {_f(r['accel_peak_hz'], '.2f')} Hz",
             f"  {label} speed power (% of the variance, resolution {_f(sp.get('resolution_hz'), '.2f')} Hz) "
             + ", ".join(f"{b} Hz {_f(v, '.1f')}" for b, v in bands.items())
             + f", > 20 Hz {_f(r['speed_power_above_20_hz_pct'], '.2g')}",
             f"  {label} units discharging in the window: flexor {_f(r['active_units_flexor'], '.1f')} "
             f"(recruited {_f(r['recruited_units_flexor'], '.1f')}), extensor {_f(r['active_units_extensor'], '.1f')} "
             f"(recruited {_f(r['recruited_units_extensor'], '.1f')})"]
    v = r.get("speed_variance")
    if v and v["total"] > 0:
        corr = ("" if v["common_corrected"] is None else
                f" (less the ensemble mean's 1/N bias: {100 * v['common_corrected'] / v['total']:.0f} / "
                f"{100 * v['trial_to_trial_corrected'] / v['total']:.0f} %)")
        lines.append(f"  {label} speed variance {v['total']:.3g} deg2/s2: common to the trials "
                     f"{100 * v['common'] / v['total']:.0f} %, trial-to-trial {100 * v['trial_to_trial'] / v['total']:.0f} %"
                     + corr)
    return lines


def _attribution_lines(label: str, r: dict) -> list[str]:
    out = _measure_lines(label, r)
    imp = r.get("impedance")
    if imp and imp.get("error"):
        out.append(f"  {label} joint impedance: not measured, the probe's noise-free run stopped: {imp['error']}")
    elif imp:
        out.append(f"  {label} joint impedance (noise-free, {imp['pulse_nm']:g} N m pulse): stiffness "
                   f"{imp['stiffness_nm_per_rad']:.2f} N m/rad, damping {imp['damping_nms_per_rad']:.3f} N m s/rad "
                   f"(fit r2 {imp['r2']:.3f})")
    dec = r.get("damping_nms_per_rad")
    if dec and dec.get("sum_of_parts") is not None:
        parts = ", ".join(f"{k} {dec[k]:.3f}" for k in ("recruited_units", "unrecruited_units", "passive_joint",
                                                       "field", "feedback"))
        out.append(f"  {label} damping by source (N m s/rad): {parts}; sum {dec['sum_of_parts']:.3f} against the "
                   f"fitted {dec['total']:.3f} (+- {dec['linearity']:.3f} between pulse signs)")
    att = r.get("attribution")
    if not att:
        return out
    cv = att["cv_speed_pct"]
    share = att["noise_share_of_speed_variance"]
    parts = ", ".join(f"{k} {'n/a' if v['mean'] is None else format(v['mean'], '.1f')}" for k, v in cv.items())
    lines = [f"  {label} CV of speed (%) by source: {parts}; discharge noise makes "
             f"{100 * share['mean']:.0f} % of the speed variance (SD across trials "
             f"{_sd(share['sd'] and 100 * share['sd'], '.0f')} %)"]
    ci = att.get("common_input_share_of_speed_variance")
    if ci:
        lines.append(f"  {label} the common synaptic input makes {100 * ci['mean']:.0f} % of the speed variance "
                     f"(SD across trials {_sd(ci['sd'] and 100 * ci['sd'], '.0f')} %)")
    split = att.get("speed_variance")
    if split:
        nt = att.get("noise_share_of_trial_to_trial_variance")
        lines.append(f"  {label} speed variance (deg2/s2) common / trial-to-trial by source: " + ", ".join(
            f"{k} {v['common']:.3g} / {v['trial_to_trial']:.3g}" for k, v in split.items())
            + ("" if nt is None else f"; discharge noise makes {100 * nt:.0f} % of the trial-to-trial part"))
    return out + lines


def level_text(level: float, unit: str) -> str:
    """A field's level as the terminal shows it: "1 N m" (unit: its kind's level_unit),
    or "1" where the level has no unit (field "none")."""
    return f"{level:g}" if unit in ("", "-") else f"{level:g} {unit}"


def flex_table(run: dict, level_unit: str = "N m") -> str:
    """The terminal table of a flexion or a sweep result; level_unit: that of its field's level."""
    if run["scenario"] == "flex":
        head = (f"slow flexion: {run['start_deg']:g} -> {run['start_deg'] + run['amplitude_deg']:g} deg at "
                f"{run['speed_deg_s']:g} deg/s, {run['trials']} trials ({run['duration_s']:.1f} s each), "
                f"feedback {'on' if run['feedback'] else 'off'}, co-contraction "
                f"{run['cocontraction_pct_mvc']:g} %MVC; measures over the last {run.get('window_s', 3.0):g} s at "
                f"constant speed")
        return "\n".join([head, _flex_header(level_unit), _flex_row(run["speed_deg_s"], run["resistance_nm"], run["field"],
                                                       run["results"])] + _attribution_lines("", run["results"]))
    rows = [_flex_header(level_unit)]
    for c in run["conditions"]:
        rows.append(_flex_row(c["speed_deg_s"], c["resistance_nm"], run["field"], c["results"]))
        rows += _attribution_lines(f"{c['speed_deg_s']:g} deg/s, {level_text(c['resistance_nm'], level_unit)}:",
                                   c["results"])
    if run.get("partial"):
        rows.append(f"(partial: {len(run['conditions'])} finished condition(s))")
    return "\n".join(rows)


def print_result(run: dict, level_unit: str = "N m") -> None:
    """Print a result's table (level_unit: that of a flexion's field level)."""
    print(isometric_table(run) if run["scenario"] == "isometric" else flex_table(run, level_unit))
