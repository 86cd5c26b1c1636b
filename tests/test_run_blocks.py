"""jit.run_blocks, the closed loop's parallel schedule: contiguous blocks of the trials,
one per thread, every block ended before it returns, a block's error raised after."""

import threading
import time

import numba
import pytest

from neuroelbow.jit import get_num_threads, run_blocks, set_num_threads


two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs numba's 2 threads")


@two_threads
def test_the_blocks_cover_the_range_once_in_numbas_static_schedule():
    seen = []
    lock = threading.Lock()

    def fn(i0, i1):
        with lock:
            seen.append((i0, i1, threading.get_ident()))

    before = get_num_threads()
    try:
        for threads, n, want in ((2, 7, [(0, 4), (4, 7)]), (2, 1, [(0, 1)]), (1, 5, [(0, 5)])):
            set_num_threads(threads)
            seen.clear()
            run_blocks(fn, n)
            assert sorted((a, b) for a, b, _ in seen) == want
            assert len({t for *_, t in seen}) == len(want)  # each block in a thread of its own
    finally:
        set_num_threads(before)


@two_threads
def test_an_error_is_raised_after_every_block_ended():
    ended = []

    def fn(i0, i1):
        if i0 == 0:
            raise ValueError("block 0")
        time.sleep(0.2)
        ended.append(i0)

    before = get_num_threads()
    try:
        set_num_threads(2)
        with pytest.raises(ValueError, match="block 0"):
            run_blocks(fn, 4)
        assert ended == [2], "the other block had ended when the error was raised"
    finally:
        set_num_threads(before)
