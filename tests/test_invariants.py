"""Physical invariants of the solver: momentum, rest without gravity, vorticity, determinism."""

import numpy as np
import pytest
import warp as wp

import pbf_warp as pbf
from helpers import merge
from pbf_warp.kernels import pbf as kernels
from pbf_warp.scene import scene_from_dict
from pbf_warp.sph import poly6

R = 0.004
S = 2 * R


def _free_block(n=10, domain=1.0, **sections):
    """An n^3 block of water in the middle of a large box, gravity off."""
    c = 0.5 * domain
    half = 0.5 * n * S
    raw = {
        "name": "free",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, "gravity": [0.0, 0.0, 0.0]},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [domain] * 3},
        "particles": {"radius": R},
        "fluid": [{"material": "water", "lower": [c - half] * 3, "upper": [c + half] * 3}],
    }
    return scene_from_dict(merge(raw, sections), "free")


@pytest.mark.parametrize("densities", ["one", "two"])
def test_density_solve_conserves_linear_momentum(densities):
    # no walls within reach, no gravity, no viscosity/vorticity: only the density constraint acts. "two": the
    # block's +x half a fluid of half the density, so the several-material passes' mass-weighted terms act
    # (Macklin et al. 2014, Eq. (2): lambda_j and s_corr weighted by the masses, summed in mass units)
    materials = {"water": {"viscosity": 0.0, "vorticity": 0.0}}
    scene = _free_block(materials=materials)
    if densities == "two":
        materials["light"] = {"density": 500.0, "viscosity": 0.0, "vorticity": 0.0}
        (block,) = scene.raw["fluid"]
        lo, hi = block["lower"], block["upper"]
        c = 0.5 * (lo[0] + hi[0])
        scene = _free_block(materials=materials, fluid=[
            {"material": "water", "lower": lo, "upper": [c, hi[1], hi[2]]},
            {"material": "light", "lower": [c, lo[1], lo[2]], "upper": hi}])
    sim = pbf.Simulator(scene, device="cpu")
    assert sim.model.multiphase == (densities == "two")
    rng = np.random.default_rng(3)
    x = sim.positions() + rng.uniform(-0.3 * S, 0.3 * S, size=(sim.particle_count, 3)).astype(np.float32)
    v = rng.normal(0.0, 0.05, size=(sim.particle_count, 3)).astype(np.float32) + np.float32([0.2, -0.1, 0.05])
    sim.state.particle_x.assign(x)
    sim.state.particle_v.assign(v)
    m = sim.model.particle_mass.numpy().astype(np.float64)
    p0 = (m[:, None] * v).sum(0)
    scale = (m[:, None] * np.abs(v)).sum()
    # the jitter really compresses it, so lambda is at work (brute-force poly6 density of the start)
    r = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=-1)
    rho = (m[None, :] * poly6(r, sim.model.smoothing_radius)).sum(1)
    assert rho.max() > 1050.0
    for _ in range(5):
        sim.step()
    p1 = (m[:, None] * sim.velocities().astype(np.float64)).sum(0)
    assert np.abs(p1 - p0).max() < 1e-5 * scale


@pytest.mark.parametrize("viscosity, cohesive", [(0.1, "water"), (0.0, "water"), (0.0, "half"), (0.1, "unlike")])
def test_xsph_and_cohesion_conserve_linear_momentum(viscosity, cohesive):
    # XSPH and cohesion are pair exchanges: what i takes from j, j must give to i. A block without gravity, XSPH or
    # cohesion on ("water": one cohesive material; "half": its -x half cohesive water, its +x half a fluid of the
    # same density without cohesion, the several-material passes; "unlike": XSPH alone, the +x half a lighter fluid
    # of another viscosity, so that the pairs across the two take the mass-weighted mean coefficient in the
    # confinement pass's second loop, kernels/pbf.py INTERFACE_LOOP), kept near the origin of a small box so that
    # float32 positions resolve its motion. With each neighbour's own volume V_j in the pair terms the XSPH block
    # changed its momentum here by 5.9e-3 of the scale at c = 0.1 and the cohesive one by 5.3e-2, and the
    # half-cohesive one took the one-material passes, which cohere across the interface (a larger such block drifted
    # at 0.11 m/s in 0.5 s)
    n, c = 8, 0.1
    half = 0.5 * n * S
    sticky = {"density": 1000.0, "viscosity": viscosity, "vorticity": 0.0, "cohesion": 0.0 if viscosity else 30.0}
    fluid = [{"material": "sticky", "lower": [c - half] * 3, "upper": [c + half] * 3}]
    dry = {"density": 1000.0, "viscosity": viscosity, "vorticity": 0.0}
    if cohesive == "unlike":
        sticky["cohesion"] = 0.0
        dry = {"density": 800.0, "viscosity": 0.02, "vorticity": 0.0}
    if cohesive in ("half", "unlike"):
        fluid = [{"material": "sticky", "lower": [c - half] * 3, "upper": [c, c + half, c + half]},
                 {"material": "dry", "lower": [c, c - half, c - half], "upper": [c + half] * 3}]
    raw = {
        "name": "pairs",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, "gravity": [0.0, 0.0, 0.0]},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [2 * c] * 3},
        "particles": {"radius": R},
        "materials": {"sticky": sticky, "dry": dry},
        "fluid": fluid,
    }
    sim = pbf.Simulator(scene_from_dict(raw, "pairs"), device="cpu")
    assert sim.model.multiphase == (cohesive in ("half", "unlike"))
    rng = np.random.default_rng(5)
    v = rng.normal(0.0, 0.05, size=(sim.particle_count, 3)).astype(np.float32)
    sim.state.particle_v.assign(v)
    m = sim.model.particle_mass.numpy().astype(np.float64)
    p0 = (m[:, None] * v).sum(0)
    for _ in range(20):
        sim.step()
    v1 = sim.velocities().astype(np.float64)
    scale = (m[:, None] * np.abs(v1)).sum()
    assert np.abs(v1 - v).max() > 0.01  # the exchanges were at work
    assert np.abs((m[:, None] * v1).sum(0) - p0).max() < 2e-4 * scale  # 6e-6, 5e-5, 4e-5 and 6e-6 measured


def test_block_at_rest_without_gravity_stays_at_rest():
    # vorticity confinement and XSPH on, and strong, so a bug in either shows as drift or clumps
    scene = _free_block(n=8, domain=0.3, materials={"water": {"viscosity": 0.2, "vorticity": 0.5}})
    sim = pbf.Simulator(scene, device="cpu")
    x0 = sim.positions()
    for _ in range(60):
        sim.step()
    x = sim.positions()
    v = sim.velocities()
    assert np.abs(v).max() < 1e-4  # m/s
    assert np.abs(x - x0).max() < 1e-2 * S
    assert np.abs(x.mean(0) - x0.mean(0)).max() < 1e-6  # no drift of the centre of mass
    assert _min_pair_distance(x) > 0.999 * S  # no clumps


def _min_pair_distance(x):
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(d2.min())


def test_vorticity_of_a_rigid_rotation_is_twice_the_angular_velocity():
    scene = _free_block(n=12, domain=0.4)
    sim = pbf.Simulator(scene, device="cpu")
    x = sim.positions()
    c = x.mean(0)
    omega_true = np.array([0.3, -1.0, 2.0], dtype=np.float32)
    v = np.cross(omega_true, x - c).astype(np.float32)
    m = sim.model
    sv = sim.solver
    sv.x_grid.assign(wp.array(x, dtype=wp.vec3, device="cpu"))  # x* in particle order
    sim.state.particle_v.assign(wp.array(v, dtype=wp.vec3, device="cpu"))
    sv._find_neighbors(sim.state)  # lists on these positions, the data sorted into slots (v into v_b)
    rest = wp.array(sv.particles.mass.numpy() / 1000.0, dtype=float, device="cpu")  # V_j at the rest density
    sv.launch(sv.passes.compute_vorticity, sim.particle_count,
              [sv.neighbors, sv.x_pred, sv.v_b, sv.particles, rest, sv.lam_acc_s, m.boundary, sv.constants],
              [sv.omega, sv.density_s, sv.lam, sv.omega_vol])
    w = sv.in_particle_order(sv.omega)
    interior = np.all(np.abs(x - c) < 0.5 * 12 * S - 2.5 * S, axis=1)
    assert interior.sum() > 100
    np.testing.assert_allclose(w[interior], np.tile(2 * omega_true, (interior.sum(), 1)), rtol=0, atol=0.1 * np.linalg.norm(2 * omega_true))
    # and the density of the rest lattice is the rest density, measured with the same kernel
    np.testing.assert_allclose(sv.in_particle_order(sv.density_s)[interior], 1000.0, rtol=1e-5)


def test_cpu_runs_are_bitwise_reproducible():
    def run():
        sim = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.008}), device="cpu")
        for _ in range(10):
            sim.step()
        return sim.positions(), sim.velocities()

    (xa, va), (xb, vb) = run(), run()
    assert np.array_equal(xa, xb) and np.array_equal(va, vb)


def test_splitting_cpu_launches_over_threads_changes_nothing(monkeypatch):
    def run(workers):
        monkeypatch.setenv("PBF_WARP_CPU_THREADS", str(workers))
        sim = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.006}), device="cpu")
        assert sim.solver.launch.workers == workers
        for _ in range(6):
            sim.step()
        return sim.positions(), sim.velocities()

    (x1, v1), (x3, v3) = run(1), run(3)
    assert np.array_equal(x1, x3) and np.array_equal(v1, v3)
