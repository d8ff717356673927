"""The neighbour passes compiled for one material and for several, launched on the same state: the oil-on-water
slab of `pbf-warp bench --overhead` after a few frames. Tells how much of the materials configuration's extra
time is the several-material code itself rather than its state (the lists, the interface), pass by pass.

    python benchmarks/pass_variants.py [--device cuda] [--size 1M] [--after 3] [--profile]

Every pass reads the same inputs for both variants (the one-material pass takes lam where the several-material
one takes m lambda, so its numbers differ, not its memory traffic or its branches). "several, mark 0/1" sets
every particle's interface mark to 0 or 1 first (the mark as found restored after), which bounds what the marked
particles' terms between materials cost. --profile launches each kernel three times between cuProfilerStart and
cuProfilerStop and times nothing, for `ncu --profile-from-start off`.
"""

import argparse
import ctypes
import time

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.kernels import pbf as kn
from pbf_warp.bench import parse_sizes
from pbf_warp.overhead_bench import _scene

REPEATS = 20


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="64k")
    ap.add_argument("--after", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    (n,) = parse_sizes(args.size)
    dev = wp.get_device(args.device)
    sim = pbf.Simulator(_scene(n, True), device=dev)
    for _ in range(args.after):
        sim.step()
    s, m, c = sim.solver, sim.model, sim.solver.constants
    c.dt = sim.frame_dt / sim.scene.simulation.substeps
    cuda = dev.is_cuda
    one = kn.ONE_MATERIAL if cuda else kn.ONE_MATERIAL_CPU
    several = s.passes
    count = m.particle_count
    with wp.ScopedDevice(dev):
        s._predict(sim.state, c.dt)
        s._find_neighbors(sim.state)
        s._warm_start()
        s._lambda(0)  # marks the interface and leaves lam, lam_mass and wall_grad for delta p
        mark = wp.clone(s.neighbors.mixed)

        def lam(passes, first):
            wp.launch(passes.compute_lambda, count,
                      [s.neighbors, s.x_pred, s.particles, m.boundary, c, first, 0],
                      [s.volume_solve, s.lam, s.lam_acc_s, s.wall_grad, s.lam_mass])

        def delta(passes):
            wp.launch(passes.compute_delta_and_collide, count,
                      [s.neighbors, s.x_start, s.x_pred, s.lam, s.lam_mass, s.wall_grad, s.particles, m.boundary, c,
                       1.0, 1, 0], [s.x_iter])

        def vort(passes):
            wp.launch(passes.compute_vorticity, count,
                      [s.neighbors, s.x_pred, s.v_a, s.particles, s.volume_solve, s.lam_acc_s, m.boundary, c, 0],
                      [s.omega, s.density_s, s.lam_acc, s.omega_vol])

        def conf(passes):
            wp.launch(passes.apply_confinement_and_xsph, count,
                      [s.neighbors, s.x_pred, s.v_a, s.omega, s.omega_vol, s.particles, c, 0], [s.v_b, s.v_confined])

        def with_mark(value, fn):
            def run(passes):
                s.neighbors.mixed.fill_(value)
                fn(passes)
                wp.copy(s.neighbors.mixed, mark)
            return run

        cases = [("lambda, first", lambda p: lam(p, 1)), ("lambda", lambda p: lam(p, 0)), ("delta p", delta),
                 ("vorticity", vort), ("confinement", conf)]
        marked = float(mark.numpy()[:count].mean()) * 100.0
        if args.profile:
            cudart = ctypes.CDLL("libcuda.so.1")
            wp.synchronize_device(dev)
            cudart.cuProfilerStart()
            for _ in range(3):
                for _, fn in cases:
                    fn(one)
                    fn(several)
            wp.synchronize_device(dev)
            cudart.cuProfilerStop()
            return

        def timed(fn, passes, restore=None):
            fn(passes)
            wp.synchronize_device(dev)
            ts = []
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                fn(passes)
                wp.synchronize_device(dev)
                ts.append(time.perf_counter() - t0)
            return 1e3 * float(np.median(ts))

        print(f"{count} particles on {dev.name} after {args.after} frames, interface mark on {marked:.2f} %; "
              f"ms a launch, median of {REPEATS} (each row alternates the variants three times):")
        for name, fn in cases:
            rows = {"one": [], "several": [], "mark 0": [], "mark 1": []}
            for _ in range(3):
                rows["one"].append(timed(fn, one))
                rows["several"].append(timed(fn, several))
                if name not in ("vorticity", "lambda, first"):
                    rows["mark 0"].append(timed(with_mark(0, fn), several))
                    rows["mark 1"].append(timed(with_mark(1, fn), several))
            print(f"  {name:13s} " + "  ".join(f"{k} {min(v):.4f}" for k, v in rows.items() if v))


if __name__ == "__main__":
    main()
