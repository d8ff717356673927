"""Where a boba pearl comes to rest depends on how its lattice lands on the tea's: the deep-tea tube of
tests/test_rigid.py (test_boba_sinks_through_deep_tea, r = 3 mm) with the pearl moved sideways by each shift [lattice
spacings], and its lowest particle [r above the floor] each second.

    PYTHONPATH=. python benchmarks/boba_placement.py [seconds=3] [pool=1] [untilted=1] [shift ...]

pool=1: the pool of test_styrofoam_floats_high_and_boba_rests_on_the_floor instead (r = 1 cm, 14 x 14 sites, water
8 layers deep, a pearl of 5 cm radius); untilted=1: the sphere sampled on the fluid's own lattice instead of the
tilted one (pbf_warp.model SPHERE_LATTICE_UP). In the pool at 2 s (twelfth session): shifts 0, 0.02, 0.2, 0.35,
0.4, 0.45 and -0.3 reached 1.51-1.67 r; 0.05, 0.1, 0.15, 0.25, 0.3, -0.1, -0.2 and -0.4 rested at 2.63-2.93 r;
untilted, 0, 0.02, 0.1, 0.2, 0.3, 0.4 and -0.2 all rested at 2.76-2.90 r.

Below 2 r a particle of the pearl has reached the floor; at 2.5-3 r the pearl rests on the floor layer of tea (README:
"Known limit: the floor layer"). On this 2-core VM (twelfth session, 2026-12-24), at 3 s: shifts 0, 0.05, 0.1, 0.15,
0.2, 0.25, 0.45, 0.5, -0.1, -0.3 and -0.4 reached 1.4-1.9 r; 0.02, 0.30, 0.35, 0.40 and -0.20 rested at 2.48-2.96 r
(0.02 and 0.30 at 2.8-3.0 r from 1 s to 6 s).
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import pbf_warp.model as model  # noqa: E402
from test_rigid import S, _settle, deep_tea, pool  # noqa: E402

args = [a for a in sys.argv[1:] if "=" not in a]
opts = dict(a.split("=", 1) for a in sys.argv[1:] if "=" in a)
seconds = int(opts.get("seconds", 3))
shifts = [float(a) for a in args] or [0.0, 0.02, 0.1, 0.2, 0.3, -0.2]
if opts.get("untilted"):
    model.sphere_lattice_rotation = lambda: np.eye(3)  # the model samples spheres through this function


def scene(shift):
    if not opts.get("pool"):
        return deep_tea(shift)
    n, depth = 14, 8
    return pool({"material": "boba", "shape": "sphere", "center": [n * S / 2 + shift * S, depth * S - 3 * S, n * S / 2],
                 "radius": 2.5 * S}, n=n, depth=depth)


for shift in shifts:
    sim = _settle(scene(shift), 60)
    r, body = sim.particle_radius, sim.body_ids() >= 0
    lows = [sim.positions()[body, 1].min() / r]
    for _ in range(seconds - 1):
        for _ in range(60):
            sim.step()
        lows.append(sim.positions()[body, 1].min() / r)
    speed = np.abs(sim.velocities()[body]).max()
    print(f"shift {shift:+.2f} spacings: lowest particle / r at 1..{seconds} s: " + " ".join(f"{v:.2f}" for v in lows)
          + f"  (the pearl's largest speed component at the end {speed:.3f} m/s)", flush=True)
