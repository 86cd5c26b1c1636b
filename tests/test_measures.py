"""Movement measures on signals with known answers."""

import numpy as np
import pytest

from neuroelbow import measures as M


def test_constant_speed_cv_zero():
    assert M.cv_pct(np.full(3000, 5.0)) == 0.0


def test_sinusoidal_ripple_cv():
    """v = v0 + a sin(2 pi f t) over whole periods: SD = a / sqrt(2), so CV = a / (sqrt(2) v0)."""
    t = np.arange(3000) / 1000.0
    v = 5.0 + 0.5 * np.sin(2 * np.pi * 4.0 * t)
    assert M.cv_pct(v) == pytest.approx(100 * 0.5 / np.sqrt(2) / 5.0, rel=1e-9)


def test_lowpass_keeps_slow_and_removes_fast_zero_phase():
    fs = 1000.0
    t = np.arange(6000) / fs
    slow = np.sin(2 * np.pi * 1.0 * t)
    fast = 0.5 * np.sin(2 * np.pi * 150.0 * t)
    y = M.lowpass_speed(slow + fast, fs)
    mid = slice(1000, 5000)  # away from the edges
    # 150 Hz through a 2nd-order 20 Hz Butterworth twice: gain (20/150)^4 ~ 3e-4
    assert np.max(np.abs(y[mid] - slow[mid])) < 2e-3
    # zero phase: the slow component is not delayed (forward-backward filtering)
    lag = np.argmax(np.correlate(y[mid], slow[mid], "full")) - (4000 - 1)
    assert lag == 0


def test_sparc_and_ldlj_reference_values():
    """docs/model.md#measures: speed exp(-5 t^2), t in [-1, 1) at 100 Hz gives SPARC = -1.41403 and
    LDLJ = -5.81636 with Balasubramanian et al.'s definitions."""
    t = np.arange(-1, 1, 0.01)
    v = np.exp(-5 * t ** 2)
    assert M.sparc(v, 100.0) == pytest.approx(-1.41403, abs=1e-5)
    assert M.ldlj(v, 100.0) == pytest.approx(-5.81636, abs=1e-5)


def test_peaks_counted():
    fs = 1000.0
    t = np.arange(5000) / fs  # 5 s
    v = 5 + np.sin(2 * np.pi * 3.0 * t - np.pi / 2)  # starts at a minimum: 15 whole maxima
    assert M.peaks_per_s(v, fs) == pytest.approx(15 / 5.0)
    assert M.peaks_per_s(np.full(1000, 2.0), fs) == 0.0


def test_peaks_count_only_prominent_ones():
    """Three submovements (dips to half the target speed, peaks at 0.5, 1.5, 2.5 s) on
    a 5 deg/s movement with a 0.2 deg/s ripple at 8 Hz (its peaks rise ~0.4 deg/s
    above their troughs): the 10 %-of-target prominence rule (0.5 deg/s) counts the
    three; every local maximum counts the ripple's too."""
    from neuroelbow.measures import PEAK_PROMINENCE_FRAC, peaks_per_s

    fs, target = 1000.0, 5.0
    t = np.arange(0, 3.0, 1 / fs)
    v = target * (0.75 + 0.25 * np.cos(2 * np.pi * (t - 0.5))) + 0.2 * np.sin(2 * np.pi * 8 * t + 0.3)
    assert peaks_per_s(v, fs, prominence=PEAK_PROMINENCE_FRAC * target) == pytest.approx(3 / 3.0)
    assert peaks_per_s(v, fs) >= 5 * 3 / 3.0
