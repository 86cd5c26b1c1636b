"""The speed's spectrum and the discharge-acceleration coherence of slow flexion under
both stimulation rules (examples/flexion_spectra.py; the docs' results page
"Discharges and the speed's spectrum").

* neuroelbow.measures.coherence on signals whose answer is known: a shared 10 Hz
  sinusoid in independent noise is coherent there; independent noises exceed the
  95 % level at about 5 % of the frequencies; bad input is one ValueError.
* The example's own measure (in-process, the same functions it runs), on the paper's
  model and the pulse rule at 5 deg/s over 40 deg, 3 trials each: the pulse rule puts
  power at 8-12 Hz into the speed, moves the acceleration's peak there, and makes
  the flexor's discharges coherent with the acceleration there; the interval rule
  does none of it;
* the control for the peak's origin: with the pool's minimum rate raised from 8 to
  12 pps the acceleration's peak moves up with it (the last-recruited units' rate).
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from neuroelbow import measures as M

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "flexion_spectra.py"


def _example():
    spec = importlib.util.spec_from_file_location("flexion_spectra_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_coherence_of_a_shared_sinusoid_and_of_independent_noise():
    """10 trials x 8 s at 1 kHz (80 one-second segments; level 1 - 0.05^(1/79) =
    0.037).  x and y share a 10 Hz sinusoid (random phase per trial) at an SNR that
    gives a true coherence of 0.5 * 0.125 / sqrt((0.5 + 1/1000)(0.125 + 1/1000)) per
    bin of Hann-windowed 1 s segments: well above 0.8 at 10 Hz (measured 0.97), where
    independent noise stays near 1/L.  Away from 10 Hz the signals are uncoupled:
    the share of 20-400 Hz bins above the level is 5 % in expectation (measured 4.2 %);
    the Hann window correlates neighbouring bins, so the bound is wide, 1-12 %."""
    rng = np.random.default_rng(0)
    t = np.arange(8000) / 1000.0
    common = np.sin(2 * np.pi * 10.0 * t + rng.uniform(0, 2 * np.pi, (10, 1)))
    x = common + rng.normal(0, 1, (10, 8000))
    y = 0.5 * common + rng.normal(0, 1, (10, 8000))
    f, c, level, n = M.coherence(x, y, 1000.0)
    assert n == 80 and level == pytest.approx(1 - 0.05 ** (1 / 79))
    assert f[10] == 10.0 and c[10] > 0.8
    far = (f >= 20) & (f <= 400)
    assert 0.01 < np.mean(c[far] > level) < 0.12
    assert np.all((c >= 0) & (c <= 1 + 1e-12))


def test_coherence_refuses_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        M.coherence(np.zeros((2, 1000)), np.zeros((3, 1000)), 1000.0)
    with pytest.raises(ValueError, match="samples per trial"):
        M.coherence(np.zeros((2, 500)), np.zeros((2, 500)), 1000.0)


@pytest.fixture(scope="module")
def rows():
    ex = _example()
    names = ("paper", "pulse", "pulse from 12 pps")
    return {r["condition"]: r for r in ex.measure(dict(ex.REALISTIC, trials=3), seed=0, conditions=names)}


@pytest.mark.slow
def test_the_pulse_rule_puts_8_to_12_hz_into_the_speed(rows):
    """Measured (8 trials, seeds 0-7): 12.3 +- 2.2 % of the speed's variance in
    8-12 Hz under the pulse rule against 0.2 +- 0.2 % under the paper's; the
    acceleration's peak at 9.1 Hz against 1.6 Hz.  With 3 trials the pulse rule's
    mean share has an SE of ~1.3 %-points, so 5 % is ~5 SE below it, and the paper's
    1 % is ~7 of its SEs (0.12) above its mean.  The peak: the recruited units fire at
    8-13 pps, the band's edges 6 and 13 Hz; the paper's lies under 4 Hz."""
    pulse, paper = rows["pulse"], rows["paper"]
    assert pulse["speed_8_12_hz_pct"]["mean"] > 5.0, pulse["speed_8_12_hz_pct"]
    assert paper["speed_8_12_hz_pct"]["mean"] < 1.0, paper["speed_8_12_hz_pct"]
    assert 6.0 <= pulse["accel_peak_hz"] <= 13.0, pulse["accel_peak_hz"]
    assert paper["accel_peak_hz"] < 4.0, paper["accel_peak_hz"]


@pytest.mark.slow
def test_the_discharges_are_coherent_with_the_acceleration_only_under_the_pulse_rule(rows):
    """3 trials x 7 s: 21 segments, 95 % level 1 - 0.05^(1/20) = 0.139.  Measured
    (8 trials): the mean coherence over 8-12 Hz of the flexor's discharges (and of its
    rectified EMG) with the acceleration is 0.37 (0.29) under the pulse rule, 0.05
    (0.04) under the paper's, where the shuffled pairs give 0.01-0.04; the mean of an
    uncoupled pair's coherence is ~1/L (0.048 here).  So: the pulse rule's above the
    level and above its shuffled control, the paper's below the level.  With 3 trials
    (seeds 0-2, and 3-5) the pulse rule's discharges give 0.24 against 0.025 shuffled
    (0.42 against 0.075): the bound 3x.  Its EMG gives 0.23 against 0.047 (0.24 against
    0.14): the shuffled pairs share the plan's deterministic acceleration (the same
    ramps and co-contraction switches every 0.5 s), and with 3 trials its mean wanders
    by a factor 3, so the EMG's bound is 1.5x."""
    for sig in ("spikes", "emg"):
        pulse, paper = rows["pulse"][f"coherence_{sig}"], rows["paper"][f"coherence_{sig}"]
        assert pulse["segments"] == 21 and pulse["level_95"] == pytest.approx(1 - 0.05 ** (1 / 20))
        assert pulse["mean_8_12_hz"] > pulse["level_95"], (sig, pulse)
        factor = 3.0 if sig == "spikes" else 1.5
        assert pulse["mean_8_12_hz"] > factor * pulse["shuffled_mean_8_12_hz"], (sig, pulse)
        assert paper["mean_8_12_hz"] < paper["level_95"], (sig, paper)


@pytest.mark.slow
def test_the_peak_moves_with_the_minimum_rate(rows):
    """Measured (8 trials): the acceleration's peak at 9.1 Hz with the paper's minimum
    rate of 8 pps, 12.9 Hz with 12 pps (the mean rate of the active units 10.2 and
    12.7 pps; against loads of 0-8 N m the mean rate doubles and the peak stays at
    8.3-9.7 Hz: the docs' second table).  The peak of a 3-trial mean spectrum wanders
    over the ripple's bump: 9.1 and 11.9 Hz with seeds 0-2, 10.3 and 12.9 Hz with
    seeds 3-5 (with the noise-free pulse area 10.6 and 12.9, 8.7 and 11.0), so each
    bound leaves ~1.5 Hz, and the shift, 2.7 and 2.6 Hz in the two seed sets,
    must be at least 1.5 Hz (with the minimum rate unchanged it would be 0 up to that
    wander)."""
    low, high = rows["pulse"]["accel_peak_hz"], rows["pulse from 12 pps"]["accel_peak_hz"]
    assert 7.0 <= low <= 11.5, low
    assert 10.5 <= high <= 15.0, high
    assert high - low >= 1.5, (low, high)
