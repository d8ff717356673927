"""How a sphere's sampling lattice decides whether a boba pearl reaches the floor: the pool of tests/test_rigid.py
(test_styrofoam_floats_high_and_boba_rests_on_the_floor: r = 1 cm, 14 x 14 sites, water 8 layers deep, a pearl of
1150 kg/m^3 and 5 cm radius) with the ball's lattice turned so that the lattice direction `up` points up, and the
ball's lowest particle [r above the floor] every 0.5 s for 4 s.

    PYTHONPATH=. PBF_WARP_CPU_THREADS=1 python benchmarks/sphere_tilt.py [up=0.22,0.21,0.953] [frames=240] [box=1]

up=0,1,0 is the fluid's own lattice (a flat facet of 3 x 3 particles at the bottom, parallel to the floor); the
default is pbf_warp.model.SPHERE_LATTICE_UP, which the model samples spheres on. On this 2-core VM (2026-12-13):
0,1,0 stayed 2.75-2.90 r from 1 s to 4 s; the default 1.55-1.62 r from 1.5 s on. box=1: a box of boba, 4 x 3 x 4
sites, in place of the ball (boxes are sampled on the fluid's lattice; `up` does not apply): its flat bottom keeps
the floor layer under it, 2.96-2.99 r from 1 s to 4 s (both cores).
"""

import sys
from pathlib import Path

import numpy as np

import pbf_warp as pbf
from pbf_warp import model as M

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_rigid import R, S, pool  # noqa: E402  (the test's own pool)

args = dict(a.split("=", 1) for a in sys.argv[1:])
frames = int(args.get("frames", 240))
up = np.array([float(t) for t in args.get("up", ",".join(map(str, M.SPHERE_LATTICE_UP))).split(",")])


n, depth = 14, 8
c = n * S / 2
ball = {"material": "boba", "shape": "sphere", "center": [c, depth * S - 3 * S, c], "radius": 2.5 * S}
if args.get("box"):
    ball = {"material": "boba", "shape": "box", "lower": [c - 2 * S, 2 * S, c - 2 * S],
            "upper": [c + 2 * S, 5 * S, c + 2 * S]}
    up = np.array(M.SPHERE_LATTICE_UP)  # no turn
sim = pbf.Simulator(pool(ball, n=n, depth=depth), device="cpu")
m = sim.model
body = m.particle_body.numpy() >= 0
turn = M.rotation_to_y(up) @ M.sphere_lattice_rotation().T  # undo the model's tilt, then tilt to `up`
x = m.initial_positions.copy()
centre = np.array(ball.get("center", [c, 3.5 * S, c]))
x[body] = (x[body] - centre) @ turn.T + centre
rest = m.body_rest.numpy()
rest[body] = rest[body] @ turn.T
m.initial_positions = x.astype(np.float32)
m.body_rest.assign(rest.astype(np.float32))
sim.state.particle_x.assign(m.initial_positions)
line = []
for f in range(frames):
    sim.step()
    if (f + 1) % 30 == 0:
        line.append(f"{(f + 1) / sim.params.fps:.1f} s {sim.positions()[sim.body_ids() >= 0, 1].min() / R:.2f}")
u = up / np.linalg.norm(up)
if args.get("box"):
    print("box of 4 x 3 x 4 sites: lowest particle / r: " + "  ".join(line))
    sys.exit(0)
print(f"lattice up ({u[0]:.3f}, {u[1]:.3f}, {u[2]:.3f}): lowest ball particle / r: " + "  ".join(line))
