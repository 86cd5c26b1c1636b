"""Synthetic surface EMG from the discharges of every motor unit of both muscles
(docs/model.md#surface-emg).

Each discharge adds its unit's motor-unit action potential (MUAP), a first-order
Hermite-Rodriguez function (Lo Conte, Merletti & Sandri 1994), starting at the
discharge's exact time within the 1 ms step (the kernel records it) and sampled at
``EmgModel.fs_hz`` (4 kHz by default).  The MUAPs are added inside the compiled loop
(kernels.add_muaps) into a buffer that holds one chunk of the run; after each chunk
:class:`EmgAccumulator` takes the finished samples, adds the optional measurement
noise, and folds them into each trial's features over its window (RMS, mean
rectified value, the sum of the rectified MUAP trains, Welch's spectrum).  So no
trial's spike trains, and no trial's EMG, are kept, except the recorded trial's
EMG (``detail_trial``), which is kept whole.

Amplitude unit: a.u., the largest unit's MUAP peak-to-peak = 1 (the model has no
volume conductor, so no absolute mV; a measured EMG normalised to its maximal
M-wave or MVC RMS compares as a ratio).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checks import number
from .jit import get_num_threads, run_blocks
from .params import ModelParams, ParameterError
from .pool import peak_forces

__all__ = ["EmgModel", "EMG_MODEL", "muap_constants", "muap_shape", "EmgAccumulator", "EmgResult", "envelope",
           "mean_frequency", "EMG_AMPLITUDE_UNIT", "STREAM_EMG_NOISE", "accumulator_bytes"]

EMG_AMPLITUDE_UNIT = "a.u. (the largest unit's MUAP peak-to-peak = 1)"
# the noise generator's spawn key under each trial's key (numpy SeedSequence): the
# noise is a function of the run's seed and the trial, like the trial's discharges
STREAM_EMG_NOISE = 7
# kernels.MUAP_HALF_WIDTH (its duration is 2 x this x lam), without importing the kernels here
_HALF_WIDTH = 3.0


@dataclass(frozen=True)
class EmgModel:
    """The surface EMG's constants (docs/model.md#surface-emg).

    fs_hz: sampling rate (an integral number of samples per step).
    amplitude_exponent: a unit's MUAP peak-to-peak grows as Fmax ** this (2/3: twitch
    force ~ surface MUAP amplitude ** 1.5, Milner-Brown & Stein 1975; 1 would be
    Fuglevand et al. 1993's proportionality to twitch force).
    lam_smallest_s, lam_largest_s: the Hermite-Rodriguez time scale of the smallest
    and the largest unit (duration 6 lam: 18 and 12.6 ms), linear in the unit's
    rank between: larger units conduct faster (Andreassen & Arendt-Nielsen 1987),
    so their surface MUAPs are shorter.
    noise_rms: additive white Gaussian measurement noise (a.u.; 0 = none), drawn
    from the trial's own seeded generator.
    nperseg: Welch segment length (samples; Hann, half-overlapping)."""

    fs_hz: float = 4000.0
    amplitude_exponent: float = 2.0 / 3.0
    lam_smallest_s: float = 3.0e-3
    lam_largest_s: float = 2.1e-3
    noise_rms: float = 0.0
    nperseg: int = 512

    def __post_init__(self):
        number("fs_hz", self.fs_hz, lo=0.0, lo_open=True)
        number("amplitude_exponent", self.amplitude_exponent, lo=0.0, hi=3.0)
        number("lam_smallest_s", self.lam_smallest_s, lo=0.0, lo_open=True, hi=0.05)
        number("lam_largest_s", self.lam_largest_s, lo=0.0, lo_open=True, hi=0.05)
        number("noise_rms", self.noise_rms, lo=0.0)
        if int(self.nperseg) != self.nperseg or self.nperseg < 16:
            raise ParameterError(f"nperseg={self.nperseg!r} must be an integer >= 16")

    def samples_per_step(self, dt: float) -> int:
        r = self.fs_hz * dt
        if abs(r - round(r)) > 1e-9 or round(r) < 1:
            raise ParameterError(f"the EMG's fs_hz={self.fs_hz:g} must be an integral multiple of the step's "
                                 f"rate ({1.0 / dt:g} Hz)")
        return int(round(r))


EMG_MODEL = EmgModel()


def accumulator_bytes(trials: int, chunk_steps: int, dt: float, *, detail_steps: int = 0, n_muscles: int = 2,
                      model: EmgModel = EMG_MODEL) -> int:
    """Peak bytes of an EmgAccumulator of trials over chunks of chunk_steps at the step
    dt (s): per trial its two sample buffers (the EMG and the rectified sum, a chunk's
    samples plus the longest MUAP's tail) and, while a chunk is folded in, two
    temporaries of a chunk's samples (the window's slice and its rectified copy; a
    third with measurement noise), its Welch spectrum and carry; plus the recorded
    trial's whole EMG (detail_steps steps).  engine.estimate_run_bytes adds it."""
    r = model.samples_per_step(dt)
    n = int(chunk_steps) * r
    tail = int(math.ceil(2.0 * _HALF_WIDTH * max(model.lam_smallest_s, model.lam_largest_s) * r / dt)) + 2
    temps = 3 if model.noise_rms > 0 else 2
    per_trial = n_muscles * 8 * (2 * (n + tail) + temps * n + model.nperseg // 2 + 1 + model.nperseg)
    return int(trials * per_trial + n_muscles * 8 * int(detail_steps) * r)


def muap_constants(params: ModelParams, model: EmgModel = EMG_MODEL, n_muscles: int = 2):
    """(amp, lam), each (M, U): each unit's MUAP peak-to-peak (a.u.: the largest
    unit's is 1) and Hermite-Rodriguez time scale (s).  Both muscles share the pool."""
    fmax = peak_forces(params.pool)
    amp = (fmax / fmax.max()) ** model.amplitude_exponent
    U = fmax.size
    rank = np.arange(U) / max(U - 1, 1)  # peak_forces rise with the index
    lam = model.lam_smallest_s + (model.lam_largest_s - model.lam_smallest_s) * rank
    tile = lambda a: np.ascontiguousarray(np.broadcast_to(a, (n_muscles, U)), dtype=np.float64)
    return tile(amp), tile(lam)


def muap_shape(t_s, amp: float, lam_s: float) -> np.ndarray:
    """The MUAP (a.u.) at times t_s (s) after its unit's discharge: the kernel's
    (kernels.add_muaps) shape, for tests and figures."""
    x = np.asarray(t_s, float) / lam_s - _HALF_WIDTH
    ptp = 2.0 * math.exp(-0.5) / math.sqrt(2.0)
    v = amp / ptp * x * np.exp(-x * x)
    return np.where((x >= -_HALF_WIDTH) & (x <= _HALF_WIDTH), v, 0.0)


def mean_frequency(f: np.ndarray, psd: np.ndarray) -> np.ndarray:
    """The spectrum's mean frequency sum f P / sum P over f > 0 (Hz), along the last
    axis; NaN where there is no power."""
    sel = f > 0
    p = psd[..., sel]
    tot = p.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 0, (p * f[sel]).sum(axis=-1) / np.where(tot > 0, tot, 1.0), np.nan)


def envelope(x: np.ndarray, fs_hz: float, cutoff_hz: float = 5.0) -> np.ndarray:
    """The rectified-smoothed EMG: |x| low-passed by a zero-phase 2nd-order
    Butterworth at cutoff_hz (the linear envelope), along the last axis."""
    from scipy import signal

    sos = signal.butter(2, cutoff_hz, fs=fs_hz, output="sos")
    return signal.sosfiltfilt(sos, np.abs(np.asarray(x, float)), axis=-1)


@dataclass
class EmgResult:
    """A run's EMG: per-trial features over each trial's window, each (T, M) (muscle
    0 the flexor), and the recorded trial's whole EMG.

    rms: root mean square (a.u.), noise included; arv: mean rectified value of the
    noise-free EMG (the rectified sum of the MUAP trains); rect_sum: mean of the sum
    of the rectified MUAP trains (a.u.); cancellation_pct: 100 (rect_sum - arv) /
    rect_sum (Keenan et al. 2005); mnf_hz: mean frequency of the Welch spectrum psd
    (T, M, nf) (a.u.^2/Hz, one-sided) at frequencies f_hz; detail: (M, n) the
    recorded trial's EMG (a.u., noise included) from t = 0 at fs_hz, or None."""

    fs_hz: float
    rms: np.ndarray
    arv: np.ndarray
    rect_sum: np.ndarray
    mnf_hz: np.ndarray
    f_hz: np.ndarray
    psd: np.ndarray
    n_samples: np.ndarray
    detail: np.ndarray | None = None
    detail_trial: int = -1

    @property
    def cancellation_pct(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.rect_sum > 0, 100.0 * (1.0 - self.arv / np.where(self.rect_sum > 0, self.rect_sum, 1.0)),
                            np.nan)

    def trial_features(self, i: int) -> dict:
        """The flexor's registered per-trial EMG measures of trial i (None where undefined)."""
        def val(x):
            x = float(x)
            return x if math.isfinite(x) else None

        return {"emg_rms": val(self.rms[i, 0]), "emg_mean_frequency_hz": val(self.mnf_hz[i, 0]),
                "emg_cancellation_pct": val(self.cancellation_pct[i, 0])}

    def take(self, rows) -> "EmgResult":
        """The features of trials rows only (the recorded trial's EMG kept if it is among them)."""
        rows = list(rows)
        det = rows.index(self.detail_trial) if self.detail_trial in rows else -1
        return EmgResult(fs_hz=self.fs_hz, rms=self.rms[rows], arv=self.arv[rows], rect_sum=self.rect_sum[rows],
                         mnf_hz=self.mnf_hz[rows], f_hz=self.f_hz, psd=self.psd[rows], n_samples=self.n_samples[rows],
                         detail=self.detail if det >= 0 else None, detail_trial=det)

    def time_s(self) -> np.ndarray:
        return np.arange(self.detail.shape[1]) / self.fs_hz


# trials folded together by EmgAccumulator.consume: a block's samples (2 muscles x 4,000
# per 1,000-step chunk at 4 kHz, ~1 MB with its Welch segments) stay in a core's cache
FOLD_BLOCK_TRIALS = 8


class EmgAccumulator:
    """The EMG of a run, chunk by chunk: owns the kernel's buffers (outputs()) and,
    after each chunk (consume), folds the finished samples into the per-trial sums.
    window: (T, 2) steps k0 <= k < k1 of each trial's features (None: the whole run)."""

    def __init__(self, model: EmgModel, params: ModelParams, keys: np.ndarray, dt: float, chunk_steps: int,
                 nsteps: int, window=None, detail_trial: int = -1):
        T, M, _ = keys.shape
        self.model = model
        self.R = model.samples_per_step(dt)
        self.fs = self.R / dt
        self.amp, self.lam = muap_constants(params, model, M)
        self.tail = int(math.ceil(2.0 * _HALF_WIDTH * float(self.lam.max()) * self.fs)) + 2
        self.nbuf = int(chunk_steps) * self.R + self.tail
        self.emg = np.zeros((T, M, self.nbuf))
        self.rect = np.zeros((T, M, self.nbuf))
        win = np.zeros((T, 2), np.int64) if window is None else np.asarray(window, np.int64)
        if window is None:
            win[:, 1] = nsteps
        win = np.broadcast_to(win, (T, 2))
        self.win = win * self.R  # in samples
        self.nper = int(model.nperseg)
        self.hop = self.nper // 2
        # the periodic Hann window (scipy.signal.get_window("hann"), Welch's default)
        self.hann = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(self.nper) / self.nper)
        self.f = np.fft.rfftfreq(self.nper, 1.0 / self.fs)
        nf = self.f.size
        self.sumsq = np.zeros((T, M))
        self.sumabs = np.zeros((T, M))
        self.sumrect = np.zeros((T, M))
        self.count = np.zeros(T, np.int64)
        self.psd = np.zeros((T, M, nf))
        self.nseg = np.zeros(T, np.int64)
        # trials that share a window are folded in together (one group per distinct window:
        # one for an isometric run or a flexion condition), each group with its Welch carry
        self.groups = []
        for w in np.unique(self.win, axis=0):
            rows = np.flatnonzero(np.all(self.win == w, axis=1))
            self.groups.append((rows, int(w[0]), int(w[1]), np.zeros((rows.size, M, 0))))
        self.rngs = None
        if model.noise_rms > 0:
            self.rngs = [np.random.default_rng(np.random.SeedSequence(int(keys[t, 0, 0]),
                                                                      spawn_key=(STREAM_EMG_NOISE,)))
                         for t in range(T)]
        self.detail_trial = detail_trial if 0 <= detail_trial < T else -1
        self.detail = np.zeros((M, int(nsteps) * self.R)) if self.detail_trial >= 0 else None

    def outputs(self) -> dict:
        """The kernel's EMG fields of kernels.Outputs."""
        return {"emg": self.emg, "emg_rect": self.rect, "emg_amp": self.amp, "emg_lam": self.lam,
                "emg_fs": float(self.fs)}

    def consume(self, k0: int, k1: int) -> None:
        """After the kernel ran steps k0..k1-1: the samples of those steps are final
        (every MUAP starts at its discharge); fold them in, shift the tail."""
        n = (k1 - k0) * self.R
        s0, s1 = k0 * self.R, k1 * self.R
        clean = self.emg[:, :, :n]
        if self.rngs is not None:
            noisy = clean + np.stack([g.normal(0.0, self.model.noise_rms, clean.shape[1:]) for g in self.rngs])
        else:
            noisy = clean
        if self.detail is not None:
            self.detail[:, s0:s1] = noisy[self.detail_trial]
        for gi, (rows, w0, w1, carry) in enumerate(self.groups):
            a, b = min(max(w0 - s0, 0), n), min(max(w1 - s0, 0), n)
            if b <= a:
                continue
            carries = {}  # each block's new Welch carry, by its first row

            def fold(i0, i1, rows=rows, carry=carry, a=a, b=b):
                carries[i0] = self._fold(rows[i0:i1], noisy, clean, a, b, carry[i0:i1])

            blocks = -(-rows.size // FOLD_BLOCK_TRIALS)
            run_blocks(fold, rows.size, per_thread=max(1, -(-blocks // get_num_threads())))
            self.groups[gi] = (rows, w0, w1, np.concatenate([carries[i] for i in sorted(carries)], axis=0))
        # the tail (MUAPs that run past the chunk) becomes the next chunk's start
        for buf in (self.emg, self.rect):
            buf[:, :, :self.tail] = buf[:, :, n:n + self.tail]
            buf[:, :, self.tail:] = 0.0

    def _fold(self, rows, noisy, clean, a: int, b: int, carry: np.ndarray) -> np.ndarray:
        """Samples a..b-1 of the chunk of trials rows into their sums and Welch
        spectra; returns their new Welch carry.  Each trial's arithmetic is its own,
        so folding the trials in blocks (on several threads: NumPy releases the GIL)
        gives every trial the same numbers as all at once."""
        x = noisy[rows, :, a:b]
        self.sumsq[rows] += np.einsum("tij,tij->ti", x, x)
        self.sumabs[rows] += np.abs(clean[rows, :, a:b]).sum(axis=2)
        self.sumrect[rows] += self.rect[rows, :, a:b].sum(axis=2)
        self.count[rows] += b - a
        return self._welch(rows, carry, x)

    def _welch(self, rows, carry: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Fold the whole Welch segments of carry + x (trials rows, (n, M, L)) into
        their spectra; returns the new carry (the samples after the last segment start
        that a whole segment does not yet cover)."""
        y = np.concatenate([carry, x], axis=2) if carry.shape[2] else x
        L = y.shape[2]
        if L < self.nper:
            return y.copy()
        ns = (L - self.nper) // self.hop + 1
        idx = np.arange(self.nper)[None, :] + self.hop * np.arange(ns)[:, None]
        seg = y[:, :, idx]  # (n, M, ns, nper)
        seg = seg - seg.mean(axis=-1, keepdims=True)
        spec = np.abs(np.fft.rfft(seg * self.hann, axis=-1)) ** 2
        self.psd[rows] += spec.sum(axis=2)
        self.nseg[rows] += ns
        return y[:, :, ns * self.hop:].copy()

    def result(self) -> EmgResult:
        cnt = np.maximum(self.count, 1)[:, None].astype(float)
        # one-sided density (a.u.^2/Hz): Welch's scaling, the mean over the segments
        scale = np.ones(self.f.size) * 2.0
        scale[0] = 1.0
        if self.nper % 2 == 0:
            scale[-1] = 1.0
        psd = self.psd * scale / (self.fs * float((self.hann ** 2).sum()))
        psd = psd / np.maximum(self.nseg, 1)[:, None, None]
        mnf = mean_frequency(self.f, psd)
        mnf = np.where(self.nseg[:, None] > 0, mnf, np.nan)
        nodata = (self.count == 0)[:, None]
        return EmgResult(fs_hz=float(self.fs), rms=np.where(nodata, np.nan, np.sqrt(self.sumsq / cnt)),
                         arv=np.where(nodata, np.nan, self.sumabs / cnt),
                         rect_sum=np.where(nodata, np.nan, self.sumrect / cnt), mnf_hz=mnf, f_hz=self.f, psd=psd,
                         n_samples=self.count.copy(), detail=self.detail, detail_trial=self.detail_trial)
