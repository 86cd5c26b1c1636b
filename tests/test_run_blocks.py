"""jit.run_blocks, the closed loop's parallel schedule: contiguous blocks of the trials, one
per thread (numba's static schedule) or several per thread handed to whichever thread is
free; every block started ended before it returns, a block's error raised after."""

import threading
import time

import numba
import pytest

from neuroelbow.jit import get_num_threads, run_blocks, set_num_threads


two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs numba's 2 threads")


@pytest.fixture
def threads():
    """set_num_threads, with the number of threads put back after the test."""
    before = get_num_threads()
    yield set_num_threads
    set_num_threads(before)


@two_threads
def test_the_blocks_cover_the_range_once_in_numbas_static_schedule(threads):
    seen = []
    lock = threading.Lock()

    def fn(i0, i1):
        with lock:
            seen.append((i0, i1, threading.get_ident()))

    for k, n, want in ((2, 7, [(0, 4), (4, 7)]), (2, 1, [(0, 1)]), (1, 5, [(0, 5)])):
        threads(k)
        seen.clear()
        run_blocks(fn, n)
        assert sorted((a, b) for a, b, _ in seen) == want
        assert len({t for *_, t in seen}) == len(want)  # each block in a thread of its own


@two_threads
def test_an_error_is_raised_after_every_block_ended(threads):
    ended = []

    def fn(i0, i1):
        if i0 == 0:
            raise ValueError("block 0")
        time.sleep(0.2)
        ended.append(i0)

    threads(2)
    with pytest.raises(ValueError, match="block 0"):
        run_blocks(fn, 4)
    assert ended == [2], "the other block had ended when the error was raised"


@two_threads
def test_more_blocks_than_threads_cover_the_range_once_whichever_thread_is_free(threads):
    """per_thread > 1: the blocks (contiguous, static sizes) cover range(n) once, in
    order of handing out, each by whichever thread is free: a slow block does not
    hold the other blocks back."""
    seen = []
    lock = threading.Lock()

    def fn(i0, i1):
        if i0 == 0:
            time.sleep(0.3)  # the first thread's block is slow: the other thread takes the rest
        with lock:
            seen.append((i0, i1, threading.get_ident()))

    threads(2)
    run_blocks(fn, 10, per_thread=4)
    assert sorted((a, b) for a, b, _ in seen) == [(0, 2), (2, 4), (4, 5), (5, 6), (6, 7), (7, 8), (8, 9),
                                                  (9, 10)]
    slow = next(t for a, _, t in seen if a == 0)
    assert [a for a, _, t in seen if t != slow] == [2, 4, 5, 6, 7, 8, 9], "the free thread took every other block"
    seen.clear()
    run_blocks(fn, 3, per_thread=4)  # at most n blocks
    assert sorted((a, b) for a, b, _ in seen) == [(0, 1), (1, 2), (2, 3)]


@two_threads
def test_an_error_stops_the_handing_out_of_blocks(threads):
    started = []

    def fn(i0, i1):
        started.append(i0)
        if i0 == 0:
            raise ValueError("block 0")
        time.sleep(0.2)

    threads(2)
    with pytest.raises(ValueError, match="block 0"):
        run_blocks(fn, 8, per_thread=4)
    assert sorted(started) == [0, 1], "no block was started after the error"
