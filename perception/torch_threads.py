"""Torch's intra-op thread count for one piece of work, restored after it.

The networks in the loop run with their own thread counts (``perception.image_threads``,
``perception.force_threads``) without changing the process's setting for other torch work
(training, tests, the other network). Switching costs nothing measurable (about 0.1 ms a
frame for the image network, measured 2026-12-14).
"""

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run the block on ``threads`` torch threads (0 or less: the process's setting)."""
    previous = torch.get_num_threads()
    switch = threads > 0 and previous != threads
    if switch:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if switch:
            torch.set_num_threads(previous)
