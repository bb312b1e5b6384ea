"""One torch thread for the span of a block: what makes sampled items byte-identical."""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def single_thread():
    """Run torch on one intra-op thread inside the block (restored after).

    A convolution's float rounding depends on how its work is split: on the batch size and on
    the number of threads (measured: item 0 differs by up to 4.5e-7 between a batch of 1 and
    of 2, and between 1 and 2 threads, enough to flip 8-bit values). One item at a time on one
    thread makes item i a function of (seed, i) only, byte for byte.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
