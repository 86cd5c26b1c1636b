"""The Python API's progress bar (tqdm on a terminal, plain lines elsewhere, or a
callable given the fraction done)."""

from __future__ import annotations

import time





# ======================================================================================
# Progress
# ======================================================================================
class Progress:
    """progress=True: on a terminal, a tqdm bar on stderr (shown only for runs longer
    than 2 s); elsewhere (a batch job's log) one plain line on stderr at most every
    PLAIN_EVERY_S, so logs stay readable.  A callable: called with the fraction
    done.  None/False: silent."""

    PLAIN_EVERY_S = 30.0

    def __init__(self, progress, total: float, desc: str, unit: str = "s"):
        import sys

        self.cb = progress if callable(progress) else None
        self.bar = None
        self.plain = False
        self.desc, self.total, self.done = desc, total, 0.0
        self.t0 = self.last = time.perf_counter()
        if progress is True:
            if sys.stderr.isatty():
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit=unit, unit_scale=False, delay=2.0, leave=False,
                                file=sys.stderr, dynamic_ncols=True,
                                bar_format="{desc}: {percentage:3.0f}% |{bar}| {n:.0f}/{total:.0f} {unit} "
                                           "simulated [{elapsed}<{remaining}]")
            else:
                self.plain = True

    def to(self, value: float):
        value = min(value, self.total)
        if self.bar is not None:
            self.bar.update(value - self.done)
        self.done = value
        if self.plain:
            now = time.perf_counter()
            if now - self.last >= self.PLAIN_EVERY_S and 0 < value < self.total:
                import sys

                el = now - self.t0
                print(f"{self.desc}: {100 * value / self.total:.0f} % ({value:.0f} of {self.total:.0f} s simulated), "
                      f"{el:.0f} s elapsed, ~{el / value * (self.total - value):.0f} s left", file=sys.stderr, flush=True)
                self.last = now
        if self.cb is not None:
            self.cb(value / self.total if self.total else 1.0)

    def close(self):
        if self.bar is not None:
            self.bar.close()
