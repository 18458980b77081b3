import os
import signal
import time

import numpy as np
import pytest

from rthcp_core.hoststalls import StallSentinel, overlapping
from rthcp_core.validation import InvalidInput


def test_overlapping_marks_exactly_the_intervals_that_share_time_with_a_gap():
    gaps = [(10.0, 11.0), (2.0, 3.0)]                        # unsorted on purpose
    intervals = [(0.0, 1.0),      # before every gap
                 (1.5, 2.5),      # runs into a gap
                 (2.2, 2.8),      # inside one
                 (2.9, 10.5),     # spans from one gap into the next
                 (3.0, 9.0),      # touches the first gap's end only: no shared time
                 (11.5, 12.0)]    # after every gap
    np.testing.assert_array_equal(overlapping(intervals, gaps),
                                  [False, True, True, True, False, False])
    assert not overlapping(intervals, np.empty((0, 2))).any()


def test_overlapping_agrees_with_a_brute_force_check():
    rng = np.random.default_rng(0)
    edges = np.sort(rng.uniform(0, 100, 40)).reshape(-1, 2)   # 20 disjoint gaps
    starts = rng.uniform(0, 100, 500)
    intervals = np.column_stack([starts, starts + rng.uniform(0, 3, 500)])
    brute = [(s < edges[:, 1]).__and__(edges[:, 0] < e).any() for s, e in intervals]
    np.testing.assert_array_equal(overlapping(intervals, edges[::-1]), brute)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs a spare core")
def test_sentinel_sees_a_stop_of_its_own_process_and_nothing_much_else():
    cpu = max(os.sched_getaffinity(0))
    with StallSentinel(cpu) as sentinel:
        time.sleep(0.05)
        stopped = time.monotonic()
        os.kill(sentinel._process.pid, signal.SIGSTOP)       # what a host stall looks like
        time.sleep(0.15)
        os.kill(sentinel._process.pid, signal.SIGCONT)
        resumed = time.monotonic()
        time.sleep(0.05)
    lengths = sentinel.gaps[:, 1] - sentinel.gaps[:, 0]
    longest = sentinel.gaps[np.argmax(lengths)]
    assert lengths.max() >= 0.14
    assert stopped - 0.01 <= longest[0] and longest[1] <= resumed + 0.05
    assert overlapping([(stopped, resumed)], sentinel.gaps)[0]
    assert sentinel.summary()["host_stall_max_ms"] >= 140


def test_sentinel_refuses_a_cpu_it_may_not_use_and_a_bad_threshold():
    with pytest.raises(InvalidInput, match="cpu = 4096"):
        StallSentinel(4096)
    with pytest.raises(InvalidInput, match="threshold_s = 0"):
        StallSentinel(min(os.sched_getaffinity(0)), threshold_s=0)
