"""The CPU threads torch uses while a rig trains.

The optimisation works on k rows (one per control point): a few small matrix products
per step, where extra threads gain little. On a busy machine they cost a lot: OpenMP
workers busy-wait for each other at every product, and with two threads on two shared
cores each step of a 52-point training ran 8-10x slower than with one. Training
therefore uses one thread unless asked for more.
"""

from contextlib import contextmanager

import torch

TRAINING_THREADS = 1


@contextmanager
def torch_threads(n):
    """Run the block with ``torch.set_num_threads(n)`` (n <= 0: leave torch's setting),
    restoring the previous count afterwards."""
    previous = torch.get_num_threads()
    if n and n > 0:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)
