"""Peak resident memory of a block of code (sampled), for the benchmark tables."""

from __future__ import annotations

import contextlib
import os
import threading
import time


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: the process's lifetime peak is the best available
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@contextlib.contextmanager
def peak_memory(interval_s: float = 0.02):
    """Yields a dict whose "peak_mb" is, on exit, the largest resident memory (MB) seen while
    the block ran, and "delta_mb" that peak above the memory at entry."""
    out = {"peak_mb": 0.0, "delta_mb": 0.0}
    start = _rss_bytes()
    peak = [start]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_bytes())
            time.sleep(interval_s)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        yield out
    finally:
        stop.set()
        th.join()
        peak[0] = max(peak[0], _rss_bytes())
        out["peak_mb"] = peak[0] / 2 ** 20
        out["delta_mb"] = (peak[0] - start) / 2 ** 20
