"""torch's intra-op thread count for a whole process: what makes an evaluation reproduce.

A closed-loop episode amplifies the last bits of a float: torch splits a matrix product's sums
across its intra-op threads, the order of those sums follows the thread count, and a different
order sends the arm a hair elsewhere, which a few hundred ticks later can be a grasp made or
missed. The shipped starter on green layouts 5000 and 5001 at its card's settings succeeds in
both on one thread and fails in both on two. `smolvla-playground eval` therefore pins the
process to one thread by default (`--threads`), the count the learning figures in
benchmarks/README.md were measured at, so that a figure reproduces on a machine with another
number of cores.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def torch_threads(n: int) -> Iterator[int]:
    """Run the body with every torch op of this process on `n` intra-op threads (0: torch's
    default, one per core), yielding the count in force; the count before is restored after."""
    import torch

    if n < 0:
        raise ValueError(f"thread count must be >= 0, got {n}")
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
