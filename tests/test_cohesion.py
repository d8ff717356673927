"""Cohesion (Akinci et al. 2013) as surface tension: a cube of liquid in zero gravity rounds up into one drop."""

import numpy as np
import pytest

import pbf_warp as pbf
from pbf_warp.scene import scene_from_dict

R = 0.005
S = 2 * R
N_SIDE = 8  # a cube of 8^3 = 512 particles, 0.08 m on a side
AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
DIAGONALS = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], dtype=float) / np.sqrt(3.0)


def cube_in_space(surface_tension):
    """A cube of water (with the given surface tension [N/m], or none) at rest in the middle of a closed box four
    times its size, without gravity: nothing but the cohesion can move it."""
    L = 4 * N_SIDE * S
    c, a = L / 2, N_SIDE * S / 2
    water = {"surface_tension": surface_tension} if surface_tension else {}
    raw = {
        "name": "cube_in_space",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, "gravity": [0.0, 0.0, 0.0]},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [L, L, L]},
        "particles": {"radius": R},
        "materials": {"water": water},
        "fluid": [{"material": "water", "lower": [c - a] * 3, "upper": [c + a] * 3}],
    }
    return pbf.Simulator(scene_from_dict(raw, "cube_in_space"), device="cpu")


def _shape(x):
    """Mean squared distance from the centre [m^2], and the cube-ness q: the reach of the body along the 8 diagonal
    directions over its reach along the 6 axes (each the mean of the 4 farthest particles' projections). A cube's q
    is sqrt(3) (its lattice's a little less), a sphere's 1."""
    d = x.astype(np.float64) - x.mean(0)

    def reach(dirs):
        return np.sort(d @ dirs.T, axis=0)[-4:].mean()

    return (d * d).sum(1).mean(), reach(DIAGONALS) / reach(AXES)


def _clusters(x, h):
    """Number of groups of particles linked by pairs closer than h (brute force over a few hundred particles):
    each particle takes the smallest label among itself and its neighbours until no label changes."""
    x = x.astype(np.float64)
    linked = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1) < h * h
    label = np.arange(len(x))
    while True:
        new = np.where(linked, label[None, :], len(x)).min(1)
        if np.array_equal(new, label):
            return len(np.unique(label))
        label = new


@pytest.mark.parametrize("sigma", [0.072, None])
def test_cohesion_rounds_a_cube_into_one_drop(sigma):
    sim = cube_in_space(sigma)
    n = sim.model.particle_count
    i0, q0 = _shape(sim.positions())
    i_sphere = 0.6 * (3.0 * n * S**3 / (4.0 * np.pi)) ** (2.0 / 3.0)  # a ball of the same volume: 3/5 R^2
    assert q0 > 1.5 and i_sphere < 0.95 * i0
    for _ in range(120):  # 2 s; the capillary time sqrt(rho L^3 / sigma) of this cube is 2.7 s
        sim.step()
    x = sim.positions()
    i1, q1 = _shape(x)
    towards_sphere = (i0 - i1) / (i0 - i_sphere)
    rounder = (q0 - q1) / (q0 - 1.0)
    print(f"sigma {sigma}: moment of inertia {100 * towards_sphere:.0f} % of the way to the sphere's, "
          f"cube-ness {100 * rounder:.0f} % of the way to a sphere's")
    assert _clusters(x, sim.model.smoothing_radius) == 1  # one body of liquid: nothing torn off
    if sigma:
        # surface tension pulls the corners in (measured at 2 s: 63 % and 69 %)
        assert towards_sphere > 0.5 and rounder > 0.5
        # and rounds the cube rather than crushing it: the density solve holds the volume. The interior ends a little
        # under-dense (973 kg/m^3 measured): the flow leaves the lattice disordered and PBF's constraint, which
        # resists only compression, does not pull it back together (nor does cohesion, whose forces cancel inside)
        ball = (3.0 * n * S**3 / (4.0 * np.pi)) ** (1.0 / 3.0)
        inner = np.linalg.norm(x - x.mean(0), axis=1) < ball - sim.model.smoothing_radius  # a full neighbourhood
        assert inner.sum() > 50
        assert 0.95 < np.mean(sim.densities()[inner]) / 1000.0 < 1.01
    else:
        # a cube at rest without cohesion is an equilibrium (PBF's constraint only resists compression): it keeps
        # its shape, so the rounding above is the cohesion's doing
        assert abs(towards_sphere) < 0.01 and abs(rounder) < 0.01
