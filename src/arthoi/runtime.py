"""Process-level settings the stages share."""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch CPU threads (0: leave torch's setting), then restore.

    The body-model optimisations work on small batched tensors: one thread avoids the
    synchronisation cost (and, on a shared CPU, oversubscription) that makes multi-threaded
    kernels several times slower (0.09 s vs 1.2 s per Anny step on this machine under load).
    """
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
