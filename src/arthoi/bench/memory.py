"""Peak resident memory of a block of code, for the benchmark tables.

On Linux the kernel keeps the process's peak (VmHWM) and resets it on request
(/proc/self/clear_refs), so the block's peak is exact (a sampling thread misses a
temporary that lives under its period) and nothing runs beside the block. Elsewhere a
thread samples the resident size. (The sampler does not slow Stage I measurably: laptop_1
190.5 s with it, 187.0 s with the kernel's peak, same machine, one after the other.)
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

_open_blocks: list[list[int]] = []  # each open exact block's peak so far (bytes)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: the process's lifetime peak is the best available
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _kernel_peak_bytes() -> int | None:
    """The process's peak resident size since the last reset (VmHWM), None where unknown."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _reset_kernel_peak() -> bool:
    """Reset VmHWM to the current resident size, first handing the peak so far to the
    enclosing blocks; False where the kernel does not allow it."""
    peak = _kernel_peak_bytes()
    if peak is None:
        return False
    for seen in _open_blocks:
        seen[0] = max(seen[0], peak)
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


@contextlib.contextmanager
def peak_memory(interval_s: float = 0.02):
    """Yields a dict whose "peak_mb" is, on exit, the largest resident memory (MB) while the
    block ran, and "delta_mb" that peak above the memory at entry (blocks may nest).
    ``interval_s``: the sampling period where the kernel's peak cannot be reset."""
    out = {"peak_mb": 0.0, "delta_mb": 0.0}
    start = _rss_bytes()
    if _reset_kernel_peak():
        seen = [start]
        _open_blocks.append(seen)
        try:
            yield out
        finally:
            _open_blocks.remove(seen)
            peak = max(seen[0], _kernel_peak_bytes() or 0)
            for outer in _open_blocks:
                outer[0] = max(outer[0], peak)
            out["peak_mb"] = peak / 2 ** 20
            out["delta_mb"] = (peak - start) / 2 ** 20
        return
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
