"""Host stalls: moments when the hypervisor stopped the whole VM, seen from a spare core.

On a shared cloud VM the host sometimes stops every vCPU at once for 1 to 100 ms, and the
guest kernel does not account it (no steal time, the thread's CPU clock keeps running), so
a latency benchmark's tail then measures the host, not the code. A sentinel process pinned
to a spare core spins on CLOCK_MONOTONIC and records every gap longer than a threshold;
because such stalls hit all vCPUs together, a timed sample whose interval overlaps one was
interrupted too. Benchmarks report the raw figures and, beside them, the figures over the
samples no stall touched: never one instead of the other.

Run as ``python -m rthcp_core.hoststalls CPU THRESHOLD_S`` it is the sentinel itself: it
prints ``ready``, spins until SIGUSR1, then prints the gaps as JSON.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from typing import Sequence

import numpy as np

from rthcp_core.validation import InvalidInput

DEFAULT_THRESHOLD_S = 0.0005   # a Python spin loop on an idle core never pauses this long


def _spin(cpu: int, threshold_s: float) -> None:
    """The sentinel's loop: the gaps between consecutive clock reads longer than threshold."""
    os.sched_setaffinity(0, {cpu})
    stop = []
    signal.signal(signal.SIGUSR1, lambda *_: stop.append(True))
    gaps: list[tuple[float, float]] = []
    print("ready", flush=True)
    clock = time.monotonic
    previous = clock()
    while not stop:
        now = clock()
        if now - previous > threshold_s:
            gaps.append((previous, now))
        previous = now
    print(json.dumps(gaps), flush=True)


class StallSentinel:
    """Context manager: a sentinel process on ``cpu`` for the duration of the block.

    Time the samples with ``time.monotonic`` (the sentinel's clock; on Linux
    ``time.perf_counter`` reads the same one) and keep the caller off ``cpu``.
    """

    def __init__(self, cpu: int, threshold_s: float = DEFAULT_THRESHOLD_S):
        available = sorted(os.sched_getaffinity(0))
        if cpu not in available:
            raise InvalidInput(f"stall sentinel cpu = {cpu}: not one of this process's CPUs "
                               f"{available}")
        if not (isinstance(threshold_s, (int, float)) and 0 < threshold_s < 1):
            raise InvalidInput(f"stall sentinel threshold_s = {threshold_s!r}: must be in "
                               f"(0, 1) s")
        self.cpu = cpu
        self.threshold_s = float(threshold_s)
        self.gaps = np.empty((0, 2))
        self._process: subprocess.Popen | None = None

    def __enter__(self) -> "StallSentinel":
        self._process = subprocess.Popen(
            [sys.executable, "-m", "rthcp_core.hoststalls", str(self.cpu), repr(self.threshold_s)],
            stdout=subprocess.PIPE, text=True)
        line = self._process.stdout.readline().strip()
        if line != "ready":
            self._process.kill()
            raise RuntimeError(f"stall sentinel did not start (said {line!r})")
        return self

    def __exit__(self, *exc) -> None:
        process, self._process = self._process, None
        process.send_signal(signal.SIGUSR1)
        try:
            out, _ = process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
            raise RuntimeError("stall sentinel did not stop within 10 s") from None
        self.gaps = np.asarray(json.loads(out), dtype=float).reshape(-1, 2)

    def summary(self) -> dict[str, float]:
        """How much the host stopped us: count, total and longest gap, for the JSON reports."""
        lengths = self.gaps[:, 1] - self.gaps[:, 0]
        return {"host_stalls": int(lengths.size),
                "host_stall_total_s": float(lengths.sum()),
                "host_stall_max_ms": float(lengths.max() * 1e3) if lengths.size else 0.0,
                "sentinel_threshold_ms": self.threshold_s * 1e3}


def overlapping(intervals: Sequence[Sequence[float]] | np.ndarray,
                gaps: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Boolean mask: which (start, end) intervals share any time with any (start, end) gap.

    Longer samples are a little likelier to be hit, so dropping the hit ones trims the tail
    slightly beyond the stalls themselves: report how many were dropped beside the figures.
    """
    spans = np.asarray(intervals, dtype=float).reshape(-1, 2)
    holes = np.asarray(gaps, dtype=float).reshape(-1, 2)
    if holes.size == 0:
        return np.zeros(len(spans), dtype=bool)
    holes = holes[np.argsort(holes[:, 0])]
    # the last gap that starts before each interval ends: does it end after the interval starts?
    # gaps never overlap each other (one clock's consecutive reads), so that one suffices
    last = np.searchsorted(holes[:, 0], spans[:, 1], side="left") - 1
    hit = last >= 0
    hit[hit] = holes[last[hit], 1] > spans[hit, 0]
    return hit


if __name__ == "__main__":
    _spin(int(sys.argv[1]), float(sys.argv[2]))
