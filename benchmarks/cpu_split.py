"""How a CPU launch split over the cores (pbf_warp.launch.Launcher) spends its time: the native split (threads
polling in native code take chunks of the launch) against the pool of Python threads (one range a thread), kernel
by kernel and per substep of SolverPBF.step, in alternating rounds on bench --overhead's bare slab.

    python benchmarks/cpu_split.py [SIZE] [--rounds N]      e.g. 64k

It prints each kernel's median call time in both, SolverPBF.step's median ms a substep in both, and the share of
the native split's chunks each thread ran (a slower core takes fewer).

On this project's 2-core VM (2026-12-13, sixth session, the pool only, 64k): the worker started 0.1-0.3 ms after
the call (4-8 ms a substep over 21 split launches); in a busy hour the calling thread's range ran 40-60 % longer
than the worker's, in a quiet one as long. Eighth session, both in one process: see README, Performance.
"""

import argparse
import time
from collections import defaultdict

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.bench import parse_sizes
from pbf_warp.launch import Launcher
from pbf_warp.overhead_bench import _scene

wp.config.quiet = True
SUBSTEPS = 4  # a round: this many substeps of each split


class TimedLauncher(Launcher):
    """Launcher with each call timed (the record goes to .calls); .native False takes the pool."""

    def __init__(self, device):
        super().__init__(device, 2)
        self.calls = []
        self.native = True
        self._kept = self._native

    def __call__(self, kernel, n, inputs, outputs):
        self._native = self._kept if self.native else None
        t0 = time.perf_counter()
        super().__call__(kernel, n, inputs, outputs)
        self.calls.append((self.native, kernel.key, time.perf_counter() - t0))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("size", nargs="?", default="64k")
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args()
    (n,) = parse_sizes(args.size)
    sim = pbf.Simulator(_scene(n, False), device="cpu")
    for _ in range(2):
        sim.step()
    s = sim.solver
    s.launch = s.cells.launch = TimedLauncher("cpu")
    if s.launch._kept is None:
        raise SystemExit("cpu_split: this machine does not take the native split (pbf_warp.launch)")
    for _ in range(SUBSTEPS):  # warm-up
        s.step(sim.state, sim.state, sim.dt)
    s.launch.calls.clear()
    before = s.launch._kept.chunks_run()
    steps = defaultdict(list)
    for r in range(2 * args.rounds):
        native = r % 2 == 0
        s.launch.native = native
        t = time.perf_counter()
        for _ in range(SUBSTEPS):
            s.step(sim.state, sim.state, sim.dt)
        steps[native].append((time.perf_counter() - t) / SUBSTEPS * 1e3)
    chunks = s.launch._kept.chunks_run() - before
    print(f"{sim.particle_count} particles, 2 threads, {args.rounds} alternating rounds of {SUBSTEPS} substeps; "
          f"SolverPBF.step median: native split {np.median(steps[True]):.1f} ms a substep "
          f"(rounds {', '.join(f'{v:.0f}' for v in steps[True])}), pool {np.median(steps[False]):.1f} "
          f"({', '.join(f'{v:.0f}' for v in steps[False])})")
    print(f"  native chunks run: calling thread {chunks[0]}, worker {chunks[1]} "
          f"({100 * chunks[1] / max(1, chunks.sum()):.0f} % by the worker)")
    by_kernel = defaultdict(lambda: defaultdict(list))
    for native, key, dt in s.launch.calls:
        by_kernel[key][native].append(dt * 1e3)
    print("  median call, ms: native / pool")
    for key, d in by_kernel.items():
        per = len(d[True]) / (args.rounds * SUBSTEPS)
        print(f"    {key[-34:]:34s} {per:2.0f} a substep: {np.median(d[True]):7.3f} / {np.median(d[False]):7.3f}")


if __name__ == "__main__":
    main()
