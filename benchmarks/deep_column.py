"""Does a column of water at rest stay at rest? A block of water on the rest lattice, `across` x `deep` x `across`
particles, in a tank of its own footprint and half as tall again, at a fixed number of substeps a frame (no CFL
substeps); every 10 frames the rms and the largest particle speed [m/s] and the highest particle over the block's
height.

    PBF_WARP_CPU_THREADS=1 python benchmarks/deep_column.py [across=8] [deep=60] [substeps=4] [iterations=4]
        [frames=40] [radius=0.004] [KEY=VALUE ...]

Any other KEY=VALUE is a simulation parameter (warm_start=0, chebyshev_rho=0, scorr_k=0, ...); water.KEY=VALUE a
parameter of the water (water.vorticity=0, water.viscosity=0). On this project's 2-core VM (2026-12-13, sixth
session), r = 4 mm, 4 substeps and 4 iterations: 8 x 40 x 8 stayed below 0.16 m/s rms; 8 x 60 x 8 reached 1.4 m/s
at frame 10 with particles at the lid, 8 x 100 x 8 2.5 m/s, 24 x 72 x 24 2.5 m/s (and 8 x 72 x 8 at r = 2 mm 2.0
m/s); 8 x 60 x 8 with 8 iterations stayed below 0.16 m/s, and 8 x 100 x 8 with 8 substeps below 0.13 m/s. Without
vorticity, XSPH, s_corr, the warm start or the Chebyshev acceleration 8 x 60 x 8 still blew up; with warm_start 0.8
or 0.9 it blew up sooner. The edge is a depth number g D dt^2 / r^2 (D the column's height, dt the substep): see the
README's "Deep water takes more substeps" and pbf_warp.simulator.depth_substeps, whose count this script's
max_substeps = substeps caps: the columns here run at the count given.
"""

import sys

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.scene import scene_from_dict

wp.config.quiet = True
args = dict(a.split("=", 1) for a in sys.argv[1:])
across = int(args.pop("across", 8))
deep = int(args.pop("deep", 60))
substeps = int(args.pop("substeps", 4))
iterations = int(args.pop("iterations", 4))
frames = int(args.pop("frames", 40))
radius = float(args.pop("radius", 0.004))
water = {k.split(".", 1)[1]: float(v) for k, v in args.items() if k.startswith("water.")}
simulation = {k: float(v) for k, v in args.items() if not k.startswith("water.")}

width, height = across * 2 * radius, deep * 2 * radius
raw = {
    "name": "deep_column",
    "description": f"a column {across} x {deep} x {across} at rest",
    "simulation": {"fps": 60, "substeps": substeps, "max_substeps": substeps, "iterations": iterations, **simulation},
    "domain": {"lower": [0.0, 0.0, 0.0], "upper": [width, 1.5 * height, width]},
    "particles": {"radius": radius},
    "materials": {"water": water},
    "fluid": [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [width, height, width]}],
}
sim = pbf.Simulator(scene_from_dict(raw, "deep_column"), device="cpu")
print(f"{across} x {deep} x {across} ({sim.particle_count} particles), r = {radius} m, {substeps} substeps, "
      f"{iterations} iterations, {simulation or ''} {water or ''}", flush=True)
for f in range(1, frames + 1):
    sim.step()
    if f % 10 == 0 or f == 3:
        speed = np.linalg.norm(sim.velocities(), axis=1)
        top = sim.positions()[:, 1].max() / height
        print(f"  frame {f:3d}: rms speed {np.sqrt((speed ** 2).mean()):.3f} m/s, fastest {speed.max():.2f} m/s, "
              f"highest particle at {top:.2f} of the column's height", flush=True)
