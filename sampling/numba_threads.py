"""How the numba kernels run: blocks of agents on torch.get_num_threads() threads.

`run_blocks(kernel, num_agents, args)` calls `kernel(first, stop, *args)` for consecutive
blocks of BLOCK_AGENTS agents; the kernels are @njit(nogil=True) and write disjoint agent
rows, so the blocks run on a thread pool of torch.get_num_threads() workers (inline for
one thread or one block).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

BLOCK_AGENTS = 32  # agents per call: one workspace each, enough blocks to balance threads


def run_blocks(kernel: Callable, num_agents: int, args: tuple) -> None:
    blocks = [(a, min(num_agents, a + BLOCK_AGENTS)) for a in range(0, num_agents, BLOCK_AGENTS)]
    if not blocks:
        return
    kernel(*blocks[0], *args)  # in this thread: a first call compiles (or loads) the kernel
    threads = min(torch.get_num_threads(), len(blocks) - 1)
    if threads <= 1:
        for first, stop in blocks[1:]:
            kernel(first, stop, *args)
        return
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for future in [pool.submit(kernel, first, stop, *args) for first, stop in blocks[1:]]:
            future.result()
