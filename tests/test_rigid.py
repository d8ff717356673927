"""Rigid bodies (shape matching, Müller et al. 2005) two-way coupled with the fluid: Archimedes, shape, momentum,
determinism, and their export."""

import numpy as np
import pytest

import pbf_warp as pbf
from pbf_warp.scene import SceneError, scene_from_dict

R = 0.01
S = 2 * R


def pool(body, n=16, depth=8, materials=None, simulation=None, height=2.2):
    """A tank n x n sites wide with water `depth` sites deep and the given [[rigid]] entries."""
    W = n * S
    raw = {
        "name": "pool",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, **(simulation or {})},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [W, height * depth * S, W]},
        "particles": {"radius": R},
        "materials": materials or {},
        "fluid": [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [W, depth * S, W]}],
        "rigid": body if isinstance(body, list) else [body],
    }
    return scene_from_dict(raw, "pool")


def _surface(sim, body):
    """Height [m] of the free surface away from the bodies: the top of the water particles there, plus r."""
    x = sim.positions()
    fluid = x[~body]
    bx = x[body]
    far = np.min(np.linalg.norm(fluid[:, None, [0, 2]] - bx[None, :, [0, 2]], axis=-1), axis=1) > 3 * S
    return fluid[far, 1].max() + R


def _settle(scene, frames):
    sim = pbf.Simulator(scene, device="cpu")
    for _ in range(frames):
        sim.step()
    return sim


def test_archimedes_box_of_600_floats_60_percent_submerged():
    n, b, bh, depth = 16, 8 * S, 4 * S, 8
    c = n * S / 2
    slab = {"material": "wood", "shape": "box", "lower": [c - b / 2, depth * S + 0.5 * S, c - b / 2],
            "upper": [c + b / 2, depth * S + 0.5 * S + bh, c + b / 2]}
    sim = _settle(pool(slab, n=n, depth=depth, materials={"wood": {"kind": "rigid", "density": 600.0}}), 150)
    body = sim.body_ids() >= 0
    x = sim.positions()[body]
    lo, hi = x[:, 1].min() - R, x[:, 1].max() + R
    submerged = (_surface(sim, body) - lo) / (hi - lo)
    print(f"box of 600 kg/m^3: {100 * submerged:.1f} % of its height submerged (Archimedes: 60 %)")
    assert abs(submerged - 0.6) <= 0.15
    assert hi - lo == pytest.approx(bh, rel=0.05)  # still flat: it floats level
    assert np.abs(sim.velocities()[body]).max() < 0.05


def test_styrofoam_floats_high_and_boba_rests_on_the_floor():
    n, depth = 14, 8
    c = n * S / 2
    ball = lambda mat, y: {"material": mat, "shape": "sphere", "center": [c, y, c], "radius": 2.5 * S}
    foam = _settle(pool(ball("styrofoam", depth * S + 3 * S), n=n, depth=depth, height=2.4), 120)
    body = foam.body_ids() >= 0
    x = foam.positions()[body]
    lo, hi = x[:, 1].min() - R, x[:, 1].max() + R
    submerged = (_surface(foam, body) - lo) / (hi - lo)
    print(f"styrofoam ball: {100 * submerged:.1f} % of its height submerged")
    assert submerged < 0.3  # 40 kg/m^3: Archimedes puts a sphere about 13 % of its height in (13.6 % here)

    # A pearl of 1150 kg/m^3 reaches the bottom, at rest. Whether a particle of it reaches the floor, or it rests on
    # the floor layer of water (held at y = r by the floor: the ball's lowest particle then 2.5-3.0 r up), depends
    # on how its lattice lands on the water's, so it is dropped at six places a fraction of a spacing apart
    # (shift, +x). Its particles lie on a tilted lattice (pbf_warp.model SPHERE_LATTICE_UP): on the fluid's own
    # lattice it rests on a flat facet of 3 x 3 particles whose hollows hold the floor layer, and none of seven
    # placements reached the floor (2.76-2.90 r at 2 s, twelfth session; benchmarks/sphere_tilt.py up=0,1,0:
    # 2.75-2.90 r from 1 s to 4 s). Tilted, 7 of 15 placements from -0.4 to +0.45 spacings reached it (1.51-1.67 r)
    # and 8 rested on the layer (2.63-2.93 r); of the six here 0, 0.2 and 0.35 reach it
    # (benchmarks/boba_placement.py pool=1 seconds=2 [untilted=1] SHIFT ...).
    lows = []
    for shift in (0.0, 0.1, 0.2, 0.3, 0.35, -0.2):
        pearl = ball("boba", depth * S - 3 * S)
        pearl["center"][0] += shift * S
        boba = _settle(pool(pearl, n=n, depth=depth), 120)
        body = boba.body_ids() >= 0
        lows.append(boba.positions()[body, 1].min() / R)
        assert np.abs(boba.velocities()[body]).max() < 0.05  # at rest
    print("boba ball: lowest particle above the floor [r], by placement: " + " ".join(f"{v:.2f}" for v in lows))
    assert max(lows) < 3.5  # at the bottom: on the floor or on its one layer of water, never two
    assert sum(v < 2.0 for v in lows) >= 2  # the tilted lattice reaches the floor from some placements


def deep_tea(shift=0.0):
    """A pearl of 1150 kg/m^3 (5 lattice spacings across) above tea 22 layers deep, in a tube 12 sites wide: the
    bundled boba_tea's pearl and depth at its own radius (r = 3 mm), the pearl moved sideways (+x) by `shift`
    lattice spacings (benchmarks/boba_placement.py tries several)."""
    r, n, depth = 0.003, 12, 22
    s = 2 * r
    raw = {
        "name": "deep_tea",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [n * s, (depth + 8) * s, n * s]},
        "particles": {"radius": r},
        "fluid": [{"material": "milk_tea", "lower": [0.0, 0.0, 0.0], "upper": [n * s, depth * s, n * s]}],
        "rigid": [{"material": "boba", "shape": "sphere",
                   "center": [n * s / 2 + shift * s, (depth + 4.67) * s, n * s / 2], "radius": 2.5 * s}],
    }
    return scene_from_dict(raw, "deep_tea")


def test_boba_sinks_through_deep_tea():
    # Without the kernel gradient correction (kernels/pbf.py correct_gradient) the tea's lattice carries a shear
    # stress proportional to its pressure, and the pearl stops in mid-depth: 19 r above the floor at 3 s here (in the
    # bundled scene's cup, 14-21 r at 4 s; likewise at r = 2.4 and 4 mm, with XSPH, vorticity or s_corr off, or with 8
    # iterations or 8 substeps). With it, the pearl sank, but slowly, held back by the artificial pressure s_corr:
    # 12.7 r above the floor at 1 s, falling at 1.6-2.5 cm/s from 0.75 s on, and 3.0 r at 3 s. Milk tea and boba have
    # no s_corr now (pbf_warp/materials.py): it falls at 0.26 / 0.14 m/s at 0.25 / 0.5 s (Newton drag in a water-thin
    # tea: ~0.3 m/s unbounded, some 0.2 m/s in this tube) and reaches the floor at 0.75 s: 1.42 r at 1 s, 1.64 r at
    # 3 s (twelfth session). Whether a particle of the pearl's (tilted, pbf_warp/model.py SPHERE_LATTICE_UP) lattice
    # reaches the floor, or the pearl comes to rest on the floor layer of tea (see "Known limit: the floor layer" in
    # the README), depends on how its lattice lands on the tea's: of 16 placements (shift -0.4 to +0.5 spacings,
    # benchmarks/boba_placement.py) 11 reach 1.4-1.9 r at 3 s and 5 rest on the layer at 2.5-3.0 r (0.02 and 0.30:
    # 2.8-3.0 r from 1 s to 6 s, at rest), and a change of rounding elsewhere can move this placement from one set
    # to the other. So the bound at 3 s is the floor or that one layer, not two; the sinking speed is checked at 1 s
    r = 0.003
    sim = _settle(deep_tea(), 60)  # 1 s
    body = sim.body_ids() >= 0
    at_1s = sim.positions()[body, 1].min()
    for _ in range(120):  # 3 s
        sim.step()
    low = sim.positions()[body, 1].min()
    print(f"boba in deep tea: lowest particle {at_1s / r:.2f} r above the floor at 1 s, {low / r:.2f} r at 3 s "
          f"(the surface is at 44 r)")
    assert at_1s < 5.0 * r  # through the 44 r of tea within 1 s: falling at 0.1 m/s or more
    assert low < 3.5 * r  # at the bottom: on the floor or on its one layer of tea (the next layer would be at 5 r)


def _pair_distances(x):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    return d[np.triu_indices(len(x), 1)]


def test_shape_is_kept_in_a_violent_scene():
    # two bodies thrown spinning into each other, the water and the walls at 3 m/s
    n, depth = 12, 4
    bodies = [
        {"material": "boba", "shape": "box", "lower": [2 * S, 6 * S, 2 * S], "upper": [5 * S, 9 * S, 6 * S],
         "velocity": [3.0, -2.0, 0.5], "angular_velocity": [10.0, 0.0, 20.0]},
        {"material": "styrofoam", "shape": "sphere", "center": [9 * S, 7.5 * S, 6 * S], "radius": 2.5 * S,
         "velocity": [-3.0, -1.0, 0.0], "angular_velocity": [0.0, 30.0, 0.0]},
    ]
    sim = pbf.Simulator(pool(bodies, n=n, depth=depth, height=2.8), device="cpu")
    ids = sim.body_ids()
    x0 = sim.positions()
    rest = [_pair_distances(x0[ids == b]) for b in range(2)]
    worst = 0.0
    for _ in range(60):
        sim.step()
        x = sim.positions()
        for b in range(2):
            worst = max(worst, np.abs(_pair_distances(x[ids == b]) / rest[b] - 1.0).max())
    print(f"largest relative change of a pair distance within a body: {worst:.2e}")
    assert worst < 0.01
    # and the bodies stayed in the domain, and apart
    lo, hi = np.array(sim.scene.domain.lower), np.array(sim.scene.domain.upper)
    assert np.all(x >= lo + R - 1e-6) and np.all(x <= hi - R + 1e-6)
    gap = np.linalg.norm(x[ids == 0][:, None] - x[ids == 1][None], axis=-1).min()
    assert gap > 1.5 * R


def test_body_and_fluid_exchange_momentum_without_creating_it():
    # no gravity, a big box: a styrofoam ball and a wooden box fly into a ball of water; no wall is reached.
    # Vorticity confinement adds momentum by design and XSPH weights pairs by their (unequal) SPH volumes, so both
    # are off, as in test_invariants: what is checked is the density solve, the coupling and the shape matching
    L = 40 * S
    c = L / 2
    raw = {
        "name": "momentum",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, "gravity": [0.0, 0.0, 0.0]},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [L, L, L]},
        "particles": {"radius": R},
        "materials": {"water": {"vorticity": 0.0, "viscosity": 0.0}, "wood": {"kind": "rigid", "density": 600.0}},
        "fluid": [{"material": "water", "shape": "sphere", "center": [c, c, c], "radius": 4 * S}],
        "rigid": [
            {"material": "styrofoam", "shape": "sphere", "center": [c - 8 * S, c + S, c], "radius": 2.5 * S,
             "velocity": [1.0, 0.0, 0.0]},
            {"material": "wood", "shape": "box", "lower": [c + 6 * S, c - 2 * S, c - 2 * S],
             "upper": [c + 10 * S, c + 2 * S, c + 2 * S], "velocity": [-1.0, 0.0, 0.0], "angular_velocity": [0, 0, 2.0]},
        ],
    }
    sim = pbf.Simulator(scene_from_dict(raw, "momentum"), device="cpu")
    m = sim.model.particle_mass.numpy().astype(np.float64)
    body = sim.body_ids()

    def momenta():
        v = sim.velocities().astype(np.float64)
        return [(m[sel, None] * v[sel]).sum(0) for sel in (body < 0, body == 0, body == 1)]

    p0 = momenta()
    scale = sum(np.abs(p).sum() for p in p0[1:])
    for _ in range(20):
        sim.step()
    p1 = momenta()
    exchanged = np.abs(p1[0] - p0[0]).max()
    created = np.abs(sum(p1) - sum(p0)).max()
    print(f"momentum: exchanged {exchanged / scale:.3f}, created {created / scale:.2e} of the bodies' |p|")
    assert exchanged > 0.1 * scale  # they did collide and push the water
    assert created < 1e-3 * scale
    x = sim.positions()
    assert np.all(x > 2 * R) and np.all(x < L - 2 * R)  # no wall was touched


def test_rigid_scene_is_the_same_for_any_thread_count(monkeypatch):
    def run(workers):
        monkeypatch.setenv("PBF_WARP_CPU_THREADS", str(workers))
        sim = pbf.Simulator(pbf.load_scene("styrofoam", overrides={"particles.radius": 0.008}), device="cpu")
        assert sim.solver.launch.workers == workers
        for _ in range(6):
            sim.step()
        return sim.positions(), sim.velocities(), sim.body_transforms()

    (x1, v1, (c1, q1)), (x3, v3, (c3, q3)) = run(1), run(3)
    assert np.array_equal(x1, x3) and np.array_equal(v1, v3)
    assert np.array_equal(c1, c3) and np.array_equal(q1, q3)


def test_body_transforms_reproduce_the_particles():
    sim = pbf.Simulator(pbf.load_scene("styrofoam", overrides={"particles.radius": 0.008}), device="cpu")
    for _ in range(10):
        sim.step()
    centre, quat = sim.body_transforms()
    rest = sim.model.body_rest.numpy()
    ids, x = sim.body_ids(), sim.positions()
    for b in range(sim.body_count):
        q = quat[b]
        qv, w = q[:3], q[3]
        p = rest[ids == b]
        rotated = p + 2.0 * np.cross(qv, np.cross(qv, p) + w * p)
        np.testing.assert_allclose(x[ids == b], centre[b] + rotated, atol=1e-5)


def test_rigid_entries_are_validated():
    base = pool({"material": "boba", "shape": "sphere", "center": [0.16, 0.1, 0.16], "radius": 0.05})
    assert base.rigids[0].material == "boba"
    with pytest.raises(SceneError, match=r"rigid\[0\]\.material"):
        pool({"material": "water", "shape": "sphere", "center": [0.16, 0.1, 0.16], "radius": 0.05})
    with pytest.raises(SceneError, match=r"rigid\[0\]\.raduis"):
        pool({"material": "boba", "shape": "sphere", "center": [0.16, 0.1, 0.16], "raduis": 0.05})
    with pytest.raises(SceneError, match=r"rigid\[0\]"):
        pool({"material": "boba", "shape": "box", "lower": [0.1, 0.1, 0.1], "upper": [0.12, 0.12, 0.12]})  # too small
    with pytest.raises(SceneError, match=r"materials\.boba\.color_scheme"):
        pool({"material": "boba", "shape": "sphere", "center": [0.16, 0.1, 0.16], "radius": 0.05},
             materials={"boba": {"color_scheme": "rainbow"}})


def test_usd_export_of_bodies_and_velocity_colours(tmp_path):
    from pxr import Usd, UsdGeom

    sim = pbf.Simulator(pbf.load_scene("boba_tea", overrides={"particles.radius": 0.006}), device="cpu")
    sim.run(frames=3, output=tmp_path / "boba.usd", progress=False)
    stage = Usd.Stage.Open(str(tmp_path / "boba.usd"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid"))
    ids = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("bodyId").Get())
    assert np.array_equal(ids, sim.body_ids())
    centre, _ = sim.body_transforms()
    for b in range(sim.body_count):
        xf = UsdGeom.Xformable(stage.GetPrimAtPath(f"/World/Bodies/body_{b:03d}"))
        assert xf.GetPrim().GetCustomDataByKey("material") == "boba"
        m = xf.ComputeLocalToWorldTransform(3)
        np.testing.assert_allclose(np.array(m.ExtractTranslation()), centre[b], atol=1e-6)
        assert len(xf.GetPrim().GetAttribute("xformOp:translate").GetTimeSamples()) == 4
    # boba is coloured by speed: per-vertex colours and opacities sampled every frame; the tea keeps its colour
    color, opacity = pts.GetDisplayColorPrimvar(), pts.GetDisplayOpacityPrimvar()
    assert color.GetInterpolation() == UsdGeom.Tokens.vertex
    assert len(color.GetAttr().GetTimeSamples()) == 4
    rgb, alpha = np.asarray(color.Get(3)), np.asarray(opacity.Get(3))
    boba = ids >= 0
    np.testing.assert_allclose(rgb[~boba], np.broadcast_to(sim.scene.materials["milk_tea"].color, rgb[~boba].shape), atol=1e-6)
    speed = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("speed").Get(3))
    fast, slow = np.argmax(np.where(boba, speed, -1)), np.argmin(np.where(boba, speed, np.inf))
    assert speed[fast] > speed[slow] and alpha[fast] < alpha[slow] <= 1.0  # faster: more transparent
