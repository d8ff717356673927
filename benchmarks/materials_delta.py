"""The delta p pass of `pbf-warp bench --overhead`'s bare and oil-on-water scenes after 3 and after 80 frames: as
the solver runs it, and without s_corr (scorr_scale 0), with the neighbour lists' statistics (pairs closer than the
rest spacing 2r, where s_corr acts; pairs across materials, where the mass-weighted terms differ) and the rms
speed (the block settles over its first second).

    python benchmarks/materials_delta.py SIZE [DEVICE]      e.g. 1e6 cuda:0, or 64000 cpu
"""
import sys, time
import numpy as np
import warp as wp
wp.config.quiet = True
import pbf_warp as pbf
from pbf_warp.overhead_bench import _scene

dev = sys.argv[2] if len(sys.argv) > 2 else "cpu"
n = int(float(sys.argv[1]))
sims = {k: pbf.Simulator(_scene(n, k == "materials"), device=dev) for k in ("bare", "materials")}
for target in (3, 80):
    for name, sim in sims.items():
        while sim.frame < target:
            sim.step()
        s = sim.solver; st = sim.state; m = s.model; c = s.constants
        c.dt = sim.frame_dt / 4
        with wp.ScopedDevice(dev):
            s._predict(st, c.dt); s._find_neighbors(st); s._warm_start(); s._lambda(0)
            def delta(scale):
                wp.launch(s.passes.compute_delta_and_collide, m.particle_count,
                          [s.neighbors, s.x_start, s.x_pred, s.lam, s.lam_mass, s.wall_grad, s.particles, m.boundary, c, scale, 1, 0],
                          [s.x_iter], device=dev)
            res = {}
            for scale in (1.0, 0.0):
                delta(scale); wp.synchronize_device(dev)
                ts = []
                for _ in range(20):
                    t0 = time.perf_counter(); delta(scale); wp.synchronize_device(dev); ts.append(time.perf_counter() - t0)
                res[scale] = 1e3 * float(np.median(ts))
        k = sim.particle_count
        x = s.x_pred.numpy()[:k]; cnt = np.minimum(s.neighbors.count.numpy()[:k], s.neighbors.index.shape[1])
        idx = s.neighbors.index.numpy()[:k]; mat = s.particles.material.numpy()[:k]
        mask = np.arange(idx.shape[1])[None, :] < cnt[:, None]
        rows = np.broadcast_to(np.arange(k)[:, None], idx.shape)[mask]; cols = idx[mask]
        dd = np.linalg.norm(x[rows] - x[cols], axis=1)
        close = (dd < 2 * sim.model.particle_radius).mean() * 100
        cross = (mat[rows] != mat[cols]).mean() * 100
        v = sim.velocities()
        print(f"frame {sim.frame:3d} {name:9s}: delta p {res[1.0]:.3f} ms, without s_corr {res[0.0]:.3f} ms; pairs {len(dd)}, "
              f"closer than 2r {close:.1f} %, across materials {cross:.2f} %, rms speed {np.sqrt((v**2).sum(1).mean()):.4f} m/s", flush=True)
