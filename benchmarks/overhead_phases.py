"""Where the materials configuration of `pbf-warp bench --overhead` spends its extra time: each phase of
SolverPBF.step, timed alone, for bare water and for the oil-on-water scene, per substep.

    python benchmarks/overhead_phases.py [--device cuda] [--size 1M] [--after 80] [--cpu-time]

--after: frames simulated before timing (the oil-on-water scene grows more costly over its first second);
--cpu-time: time each phase by this thread's CPU time instead of the wall clock (steadier on a shared CPU; only
meaningful with PBF_WARP_CPU_THREADS=1, when every launch runs on this thread).
"""

import argparse
import time

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.bench import _phase_times, parse_sizes
from pbf_warp.overhead_bench import _scene

ROUNDS, SUBSTEPS = 8, 2  # alternating rounds, substeps of each configuration a round


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="64k")
    ap.add_argument("--after", type=int, default=3)
    ap.add_argument("--cpu-time", action="store_true")
    args = ap.parse_args()
    clock = time.thread_time if args.cpu_time else time.perf_counter
    (n,) = parse_sizes(args.size)
    sims = {k: pbf.Simulator(_scene(n, k == "materials"), device=args.device) for k in ("bare", "materials")}
    for sim in sims.values():
        for _ in range(args.after):
            sim.step()
    rounds = {k: [] for k in sims}  # each round's ms per substep of every phase (pbf_warp.bench's phase timing)
    for _ in range(ROUNDS):
        for name, sim in sims.items():
            rounds[name].append(_phase_times(sim, SUBSTEPS, clock))
    print(f"{sims['bare'].particle_count} particles on {wp.get_device(args.device).name}, after {args.after} frames, "
          f"ms per substep ({'CPU time of this thread' if args.cpu_time else 'wall'}), median of {ROUNDS} rounds:")
    for name, rs in rounds.items():
        per = {k: float(np.median([r[k] for r in rs])) for k in rs[0]}
        print(f"  {name:10s} total {sum(per.values()):8.3f}  " +
              "  ".join(f"{k} {v:.3f}" for k, v in per.items() if v >= 0.005))


if __name__ == "__main__":
    main()
