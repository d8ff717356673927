"""What holds the layer of water under a resting boba ball: the pool of tests/test_rigid.py
(test_styrofoam_floats_high_and_boba_rests_on_the_floor, r = 1 cm, 14 x 14 sites, water 8 layers deep) after
`frames`, one lambda pass (the solver's own compute_lambda) on the final x*, then for each particle of the floor
layer under the ball its density, its pressure-like P = m lambda, and the radial (outward from the ball's axis) and
vertical parts of the pressure pair terms on it, summed by what the neighbour is: the ball, the layer under the
ball, the floor layer beside it, or the water above. The pair terms are re-evaluated here in numpy as
(P_i + P_j) grad W_ij with the plain spiky gradient (no gradient correction, no s_corr), in arbitrary units: a
diagnostic of directions and balances, not the solver's exact delta p. It found the layer in the hollows of the
ball's flat bottom facet; since spheres are sampled on a tilted lattice (pbf_warp.model SPHERE_LATTICE_UP) the ball
reaches the floor and little of that layer is left under it (benchmarks/sphere_tilt.py compares the two).

    PYTHONPATH=. PBF_WARP_CPU_THREADS=1 python benchmarks/boba_film.py [frames=120] [density=1150]
"""

import sys
from pathlib import Path

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.sph import spiky_grad_magnitude

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_rigid import R, S, pool  # noqa: E402  (the test's own pool)

args = dict(a.split("=", 1) for a in sys.argv[1:])
frames, density = int(args.get("frames", 120)), float(args.get("density", 1150.0))
n, depth = 14, 8
c = n * S / 2
ball = {"material": "boba", "shape": "sphere", "center": [c, depth * S - 3 * S, c], "radius": 2.5 * S}
sim = pbf.Simulator(pool(ball, n=n, depth=depth, materials={"boba": {"density": density}}), device="cpu")
for _ in range(frames):
    sim.step()
s = sim.solver
vol_a, lam_a, acc_a = wp.zeros_like(s.volume_solve), wp.zeros_like(s.lam), wp.zeros_like(s.lam)
wp.launch(s.passes.compute_lambda, sim.particle_count,
          [s.neighbors, s.x_pred, s.particles, sim.model.boundary, s.constants, 1, 0],
          [vol_a, lam_a, acc_a, wp.zeros_like(s.x_pred), wp.zeros_like(s.lam)],
          device=sim.model.device)
x = s.x_pred.numpy()
mass, body = s.particles.mass.numpy(), s.particles.body.numpy()
rho = mass / vol_a.numpy()  # the lambda pass writes V = m / rho
P = lam_a.numpy() * mass
h, count, index = s.constants.h, s.neighbors.count.numpy(), s.neighbors.index.numpy()
b = np.where(body >= 0)[0]
centre, low = x[b].mean(0), x[b, 1].min()
fluid = np.where(body < 0)[0]
lateral = np.linalg.norm(x[:, [0, 2]] - centre[[0, 2]], axis=1)
floor = fluid[x[fluid, 1] < 2 * R]
film = floor[lateral[floor] < 3.5 * R]
beside = floor[lateral[floor] > 8 * R]
bottom = b[x[b, 1] < low + R]
print(f"{sim.particle_count} particles, ball of {density:g} kg/m^3, t = {frames / sim.params.fps:.2f} s: lowest ball "
      f"particle {low / R:.2f} r above the floor")
print(f"P = m lambda: ball bottom {P[bottom].mean():.2e}, layer under the ball {P[film].mean():.2e}, floor layer "
      f"beside {P[beside].mean():.2e}; density of the floor layer beside {rho[beside].mean():.1f} kg/m^3")
for i in film:
    out = np.array([x[i, 0] - centre[0], 0.0, x[i, 2] - centre[2]])
    out /= max(np.linalg.norm(out), 1e-12)
    parts = {}
    for k in range(min(count[i], index.shape[1])):
        j = index[i, k]
        d = x[i] - x[j]
        r = np.linalg.norm(d)
        if r >= h or r == 0.0:
            continue
        push = spiky_grad_magnitude(r, h) * d / r * (P[i] + P[j])  # away from j where the pressures are positive
        kind = "ball" if body[j] >= 0 else ("under" if j in film else ("beside" if x[j, 1] < 2 * R else "above"))
        parts[kind] = parts.get(kind, 0.0) + np.array([push @ out, push[1]])
    terms = "  ".join(f"{k}: out {v[0]:+.1e} up {v[1]:+.1e}" for k, v in sorted(parts.items()))
    print(f"  r_xz {lateral[i] / R:4.2f} r  rho {rho[i]:6.1f}  P {P[i]:+.1e}  {terms}")
