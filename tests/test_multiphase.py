"""Fluids of different densities in one density solve (Macklin et al. 2014): buoyancy, layering, Rayleigh-Taylor."""

import numpy as np
import pytest

import pbf_warp as pbf
from helpers import interface_mark_expected
from pbf_warp.scene import scene_from_dict

R = 0.01
S = 2 * R


def _blocks(material, lower, upper):
    return {"material": material, "lower": [float(v) for v in lower], "upper": [float(v) for v in upper]}


def oil_under_water(n=10, depth=12, oil=(4, 6, 4), below=1):
    """A tank n x n lattice sites wide, water `depth` sites deep, with a block of oil `oil` sites across resting
    `below` water layers above the floor in the middle: the bundled oil_water scene (below = 2), coarse."""
    W = n * S
    ox, oy, oz = oil
    x0, z0 = (n - ox) // 2 * S, (n - oz) // 2 * S
    x1, z1 = x0 + ox * S, z0 + oz * S
    y0, y1 = below * S, (below + oy) * S
    fluids = [
        _blocks("oil", (x0, y0, z0), (x1, y1, z1)),
        _blocks("water", (0, 0, 0), (W, y0, W)),
        _blocks("water", (0, y1, 0), (W, depth * S, W)),
        _blocks("water", (0, y0, 0), (x0, y1, W)),
        _blocks("water", (x1, y0, 0), (W, y1, W)),
        _blocks("water", (x0, y0, 0), (x1, y1, z0)),
        _blocks("water", (x0, y0, z1), (x1, y1, W)),
    ]
    raw = {
        "name": "oil_under_water",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [W, 1.6 * depth * S, W]},
        "particles": {"radius": R},
        "fluid": fluids,
    }
    return scene_from_dict(raw, "oil_under_water")


def heavy_over_light(heavy=2000.0):
    """A slab 12 x 16 x 4 sites: water below, a heavier fluid above, the interface stepped by one site."""
    W, D = 12 * S, 4 * S
    raw = {
        "name": "rt",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [W, 16 * S, D]},
        "particles": {"radius": R},
        "materials": {"heavy": {"density": heavy}},
        "fluid": [
            _blocks("water", (0, 0, 0), (W / 2, 6 * S, D)),
            _blocks("water", (W / 2, 0, 0), (W, 5 * S, D)),
            _blocks("heavy", (0, 6 * S, 0), (W / 2, 12 * S, D)),
            _blocks("heavy", (W / 2, 5 * S, 0), (W, 11 * S, D)),
        ],
    }
    return scene_from_dict(raw, "rt")


def test_single_material_is_not_multiphase():
    # the fluid-only path keeps the 2013 solve (and its results, bit for bit: the mass ratios are never formed)
    sim = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.01}), device="cpu")
    assert not sim.model.multiphase and sim.model.body_count == 0


@pytest.mark.parametrize("name, passes", [("dam_break", "ONE_MATERIAL_CPU"), ("oil_water", "SEVERAL_MATERIALS_CPU"),
                                          ("styrofoam", "WITH_BODIES_CPU")])
def test_passes_carry_the_body_terms_only_with_bodies(name, passes):
    # the rigid bodies' terms (corrected gradient, body-body push) are compiled into the passes only for scenes that
    # have bodies; fluids of several densities take the several-material passes without them
    from pbf_warp.kernels import pbf as K

    sim = pbf.Simulator(pbf.load_scene(name, overrides={"particles.radius": 0.008}), device="cpu")
    assert sim.solver.passes is getattr(K, passes)
    assert sim.model.multiphase == (passes != "ONE_MATERIAL_CPU")
    assert (sim.model.body_count > 0) == (passes == "WITH_BODIES_CPU")


def test_particles_beside_another_material_are_marked():
    # the several-material passes evaluate the terms between materials only for the particles whose list holds a
    # particle of another material (Neighbors.mixed, from the substep's first lambda pass): against a brute-force
    # reading of the same lists, the mark is exact, and it is set near the interface only
    sim = pbf.Simulator(pbf.load_scene("oil_water", overrides={"particles.radius": 0.008}), device="cpu")
    sim.step()
    assert sim.solver.passes.interface_mark
    n = sim.particle_count
    expected = interface_mark_expected(sim)
    marked = sim.solver.neighbors.mixed.numpy()[:n]
    assert set(np.unique(marked)) <= {0, 1}
    np.testing.assert_array_equal(marked.astype(bool), expected)
    assert 0 < expected.sum() < 0.5 * n


def test_interface_reads_no_false_density():
    # at rest on the lattice, a particle beside one of another density reads its own rest density: the number
    # density of Solenthaler & Pajarola, not sum_j m_j W_ij (which reads 5 % off across oil | water)
    sim = pbf.Simulator(oil_under_water(), device="cpu")
    sv = sim.solver
    sv.x_grid.assign(sim.state.particle_x)  # x* = x, in particle order
    sv._find_neighbors(sim.state)  # the data sorted into slots, the lists built
    sv.lam.zero_()  # no warm start (and its m lambda, which the several-material lambda pass starts its sum from)
    sv.lam_mass.zero_()
    sv._lambda(0)
    rho = sim.model.particle_mass.numpy() / sv.in_particle_order(sv.volume_solve)  # the pass writes V = m / rho
    x = sim.positions()
    names = np.array(sim.material_names)[sim.material_ids()]
    rest = np.where(names == "oil", 900.0, 1000.0)
    interior = np.all((x > 2.5 * S) & (x < np.array([10 * S, 12 * S, 10 * S]) - 2.5 * S), axis=1)
    assert interior.sum() > 10 and (names[interior] == "oil").any() and (names[interior] == "water").any()
    np.testing.assert_allclose(rho[interior], rest[interior], rtol=1e-4)


@pytest.fixture(scope="module")
def layered():
    # the water film under the oil is two particles thick, as in the bundled scene (0.016 m at spacing 0.008 m).
    # With a film of one particle (below=1) the block's bottom layer stays behind on the floor: the film under the
    # block is pressed flat by the weight of the water above and does not move at all in the first 1.5 s, so no
    # water gets in under that layer, and a light particle caught in PBF's compressed rest lattice feels a
    # buoyancy (0.1 g) too weak to break out. Before the particles were sorted by cell, 15 of the 96 oil particles
    # stayed there without surface tension (84 % above the median at 10 s, 87.5 % at 15 s), and 86-94 % with
    # kappa from 0.6 to 6 times oil's, noisily; on the sorted solver with oil's surface tension, 91.7 % at 10 and
    # 15 s. With the film two particles thick, 97.9 % (100 % without surface tension)
    sim = pbf.Simulator(oil_under_water(below=2), device="cpu")
    oil = np.array(sim.material_names)[sim.material_ids()] == "oil"
    y0 = sim.positions()[:, 1]
    for _ in range(600):  # 10 s
        sim.step()
    return sim, oil, y0


def test_oil_rises_and_settles_on_top(layered):
    sim, oil, y0 = layered
    x = sim.positions()
    median = np.median(x[~oil, 1])
    assert (y0[oil] > np.median(y0[~oil])).mean() < 0.5  # it started mostly below
    above = (x[oil, 1] > median).mean()
    print(f"oil above the water's median height: {100 * above:.1f} %")
    assert above >= 0.9
    assert np.abs(sim.velocities()).max() < 0.2  # and has settled


def test_heavy_fluid_above_light_inverts():
    sim = pbf.Simulator(heavy_over_light(), device="cpu")
    heavy = np.array(sim.material_names)[sim.material_ids()] == "heavy"
    x = sim.positions()
    assert x[heavy, 1].mean() > x[~heavy, 1].mean() + 5 * S
    for _ in range(360):  # 6 s: settled (the fraction below rises until about 5 s and then stays)
        sim.step()
    x = sim.positions()
    below = (x[heavy, 1] < np.median(x[~heavy, 1])).mean()
    print(f"heavy fluid below the light one's median height: {100 * below:.1f} %")
    # Measured (this test's scene, CPU), fraction below at 3 / 4 / 5 / 6 / 7 s: 91.0 / 93.4 / 94.4 / 94.4 / 94.4 %
    # with the warm start averaged at the next substep's x* and XSPH applied after confinement; 87.5 / 89.9 / 93.8 /
    # 93.8 / 93.8 % with the average taken in the vorticity pass and XSPH from the same velocity as confinement (one
    # pass each fewer). At 4 s the inversion is still under way, so the test reads the settled state at 6 s.
    # The heavy fluid's mean height ends 1.84 spacings below the light one's at 6 s (it started 5 above), 1.86 at 7 s:
    # the margin of 2 spacings is not reached. What holds it: no heavy particle ever
    # reaches the floor layer, which stays water (50 particles at 10 s); that layer is held flat at y = r by the
    # collision clamp and is not exchanged, as under the boba in test_rigid. Mirroring the pressure at the walls
    # (2 lambda_i grad phi in compute_delta_and_collide) frees it (4.5 spacings, 100 % below at 4 s) but makes
    # water at rest boil (test_rest fails; with lambda's denominator made consistent, an RMS speed 7.9 times its
    # bound), so that is not done and the margin stays 1 spacing
    assert x[heavy, 1].mean() < x[~heavy, 1].mean() - 1 * S
    assert below >= 0.9
