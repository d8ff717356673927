"""Kernel launches that use every CPU core.

A Warp CPU launch runs its threads one after another on the calling thread, but it releases the GIL while it
runs. So a launch of n threads can be split into contiguous ranges launched from a pool of Python threads,
each on its own core. Every kernel launched this way takes ``offset: int`` as its last input and starts with
``tid = wp.tid() + offset``. Outputs are written per thread index, so the ranges never write to the same
element and the result is bitwise the same as one launch, whatever the number of workers.

On CUDA, and during graph capture, it is one ordinary launch with offset 0.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import warp as wp

# below this many threads a launch is not split: the pool's overhead would exceed the gain
MIN_SPLIT = 2048


def default_cpu_workers() -> int:
    """Worker threads for CPU launches: PBF_WARP_CPU_THREADS, else the cores this process may use."""
    env = os.environ.get("PBF_WARP_CPU_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Launcher:
    """``launcher(kernel, n, inputs, outputs)``: one launch on CUDA, split over worker threads on the CPU."""

    def __init__(self, device, workers: int | None = None):
        self.device = wp.get_device(device)
        self.workers = 1 if self.device.is_cuda else (workers or default_cpu_workers())
        self._pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="pbf-warp") if self.workers > 1 else None

    def __call__(self, kernel, n: int, inputs: list, outputs: list):
        if self._pool is None or n < MIN_SPLIT:
            wp.launch(kernel, n, [*inputs, 0], outputs, device=self.device)
            return
        k = self.workers
        bounds = [n * w // k for w in range(k + 1)]
        # ranges 1 .. k-1 go to the pool, range 0 runs here: the calling thread works instead of waiting
        futures = [
            self._pool.submit(
                wp.launch, kernel, bounds[w + 1] - bounds[w], [*inputs, bounds[w]], outputs, device=self.device
            )
            for w in range(1, k)
            if bounds[w + 1] > bounds[w]
        ]
        try:
            wp.launch(kernel, bounds[1], [*inputs, 0], outputs, device=self.device)
        finally:
            for f in futures:
                f.result()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
