"""How a CPU launch split over two threads (pbf_warp.launch.Launcher) spends its time, kernel by kernel: how long
after the call the worker's range starts (its wake-up and the GIL), how long each range runs, and the whole call,
per substep of SolverPBF.step on bench --overhead's bare slab.

    python benchmarks/cpu_split.py [SIZE] [--pin]      e.g. 64k

--pin: the calling thread on the first CPU this process may use and the worker on the second. On this project's
2-core VM (2026-12-13, sixth session, 64k): the worker started 0.1-0.3 ms after the call (4-8 ms a substep over 21
split launches); in a busy hour the calling thread's range ran 40-60 % longer than the worker's, in a quiet one as
long; pinning changed nothing measurable (the step took 98-134 ms pinned and 104-166 ms not, alternating).
"""

import os
import sys
import time
from collections import defaultdict

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.bench import parse_sizes
from pbf_warp.launch import MIN_SPLIT, Launcher
from pbf_warp.overhead_bench import _scene

wp.config.quiet = True
SUBSTEPS = 4


class TimedLauncher(Launcher):
    """Launcher's two-way split, each range timed (the record goes to .calls)."""

    def __init__(self, device):
        super().__init__(device, 2)
        self.calls = []

    def __call__(self, kernel, n, inputs, outputs):
        if n < MIN_SPLIT:
            wp.launch(kernel, n, [*inputs, 0], outputs, device=self.device)
            return
        half = n // 2
        t0 = time.perf_counter()

        def worker():
            t1 = time.perf_counter()
            wp.launch(kernel, n - half, [*inputs, half], outputs, device=self.device)
            return t1, time.perf_counter()

        future = self._pool.submit(worker)
        wp.launch(kernel, half, [*inputs, 0], outputs, device=self.device)
        t_main = time.perf_counter()
        t1, t2 = future.result()
        self.calls.append((kernel.key, t1 - t0, t_main - t0, t2 - t1, time.perf_counter() - t0))


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    (n,) = parse_sizes(args[0] if args else "64k")
    sim = pbf.Simulator(_scene(n, False), device="cpu")
    for _ in range(2):
        sim.step()
    s = sim.solver
    s.launch = s.cells.launch = TimedLauncher("cpu")
    if "--pin" in sys.argv:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[0]})
        s.launch._pool.submit(os.sched_setaffinity, 0, {cpus[1 % len(cpus)]}).result()
    for _ in range(SUBSTEPS):  # warm-up
        s.step(sim.state, sim.state, sim.dt)
    s.launch.calls.clear()
    t = time.perf_counter()
    for _ in range(SUBSTEPS):
        s.step(sim.state, sim.state, sim.dt)
    step_ms = (time.perf_counter() - t) / SUBSTEPS * 1e3
    print(f"{sim.particle_count} particles, SolverPBF.step {step_ms:.1f} ms a substep "
          f"({'pinned' if '--pin' in sys.argv else 'not pinned'}); ms, medians over {SUBSTEPS} substeps:")
    by_kernel = defaultdict(list)
    for key, *times in s.launch.calls:
        by_kernel[key].append(times)
    delays = 0.0
    for key, rows in by_kernel.items():
        r = 1e3 * np.array(rows)
        delays += r[:, 0].sum() / SUBSTEPS
        print(f"  {key[-34:]:34s} {len(rows) / SUBSTEPS:2.0f} a substep: worker starts after {np.median(r[:, 0]):.3f}, "
              f"ranges {np.median(r[:, 1]):.3f} (calling thread) / {np.median(r[:, 2]):.3f} (worker), "
              f"call {np.median(r[:, 3]):.3f}")
    print(f"  the worker's start delays add up to {delays:.2f} ms a substep")


if __name__ == "__main__":
    main()
