"""Water at rest stays at rest: incompressible, level, and quiet (no boiling).

A tank 20 particles deep, 60 fps with the default 4 substeps x 4 iterations, held for 2 s of simulated time.
"""

import numpy as np
import pytest

import pbf_warp as pbf
from helpers import tank_scene
from pbf_warp.sph import poly6

NX, NY = 10, 20
R = 0.004
S = 2 * R
H = NY * S  # initial depth [m]


@pytest.fixture(scope="module")
def settled():
    scene = tank_scene(nx=NX, ny=NY, nz=NX, radius=R)
    assert (scene.simulation.substeps, scene.simulation.iterations) == (4, 4)
    sim = pbf.Simulator(scene, device="cpu")
    history = []
    for _ in range(120):  # 2 s
        sim.step()
        history.append((sim.positions(), sim.velocities(), sim.densities()))
    return sim, history


def _interior(x):
    side = np.all((x[:, [0, 2]] > 2 * S) & (x[:, [0, 2]] < NX * S - 2 * S), axis=1)
    return side & (x[:, 1] > 2 * S) & (x[:, 1] < x[:, 1].max() - 3 * S)


def _gauge_heights(sim, x):
    """Free-surface height [m] at four wave gauges, as SPH wave gauges measure it.

    At each gauge (a vertical line in the interior) the surface is the highest point where the colour function
    c(p) = sum_j V W(p - x_j) is at least 1/2, V the rest volume of a particle; the rest lattice gives H there.
    """
    V, h = sim.model.lattice.volume, sim.model.smoothing_radius
    ys = np.arange(H - 5 * S, H + 2 * S, S / 200)
    out = []
    for gx in (3 * S, 7 * S):
        for gz in (3 * S, 7 * S):
            p = np.stack([np.full_like(ys, gx), ys, np.full_like(ys, gz)], 1)
            c = V * poly6(np.linalg.norm(p[:, None, :] - x[None, :, :].astype(np.float64), axis=-1), h).sum(1)
            out.append(ys[c >= 0.5].max())
    return np.array(out)


def test_interior_compression(settled):
    _, history = settled
    for x, _, rho in history[60:]:  # the second second
        comp = rho[_interior(x)] / 1000.0 - 1.0
        assert comp.mean() <= 0.01
        assert comp.max() <= 0.03


def test_free_surface_height_and_level(settled):
    sim, history = settled
    g0 = _gauge_heights(sim, sim.model.initial_positions)
    assert np.all(np.abs(g0 - H) < 0.01 * H)  # the gauges read the lattice's height
    for x, _, _ in history[60::6]:
        g = _gauge_heights(sim, x)
        # within 2.5 % of the initial height, measured alike: the column's compression (4 iterations; the interior's
        # mean is checked above to 1 %) and the top layer's settling. Measured 1.6-2.0 % low over the second second
        # (1.3-1.9 % before XSPH and cohesion took the pair's mean volume, whose hydrostatic pressure is nearer
        # rho0 g (H - y): pbf-warp validate's hydrostatic case, 1.14 % of rho0 g H at most against 1.37 %)
        assert np.all(np.abs(g - g0) <= 0.025 * g0), g / g0
        assert np.ptp(g) <= 0.25 * S  # level: the gauges agree to a quarter spacing


def test_no_boiling(settled):
    _, history = settled
    _, v, _ = history[-1]
    rms = np.sqrt((v**2).sum(1).mean())
    assert rms < 0.01 * np.sqrt(9.81 * H)


def test_walls_carry_density(settled):
    # the particles touching the floor read the rest density, not the ~55 % a wall without a density term gives
    sim, history = settled
    x, _, rho = history[-1]
    floor = (x[:, 1] < 1.5 * R) & np.all((x[:, [0, 2]] > 2 * S) & (x[:, [0, 2]] < NX * S - 2 * S), axis=1)
    assert floor.sum() > 10
    assert abs(rho[floor].mean() / 1000.0 - 1.0) < 0.03
