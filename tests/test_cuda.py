"""CUDA: the same kernels agree with the CPU backend, and a captured frame replays like an eager one.

Skipped on machines without a CUDA device (CI); run on the GPU machine whenever device code changes.
"""

import numpy as np
import pytest

import pbf_warp as pbf
from helpers import interface_mark_expected, requires_cuda

pytestmark = requires_cuda


def _dam(device, frames, **kw):
    scene = pbf.load_scene("dam_break", overrides={"particles.radius": 0.006})
    sim = pbf.Simulator(scene, device=device, **kw)
    for _ in range(frames):
        sim.step()
    return sim


def test_cpu_and_cuda_agree_statistically_on_a_dam_break():
    a, b = _dam("cpu", 24), _dam("cuda", 24)
    xa, xb = a.positions(), b.positions()
    front_a, front_b = xa[:, 0].max(), xb[:, 0].max()
    print(f"dam break r = 6 mm, 24 frames: front cpu {front_a:.4f} m, cuda {front_b:.4f} m; mean height cpu "
          f"{xa[:, 1].mean():.4f} m, cuda {xb[:, 1].mean():.4f} m; mean density cpu {a.densities().mean():.1f}, "
          f"cuda {b.densities().mean():.1f} kg/m^3")
    assert abs(front_a - front_b) < 0.05 * front_a
    assert abs(xa[:, 1].mean() - xb[:, 1].mean()) < 0.05 * xa[:, 1].mean()
    assert abs(a.densities().mean() - b.densities().mean()) < 0.01 * 1000.0
    # both stay in the box
    for x in (xa, xb):
        assert np.all(x >= 0.0) and np.all(x <= np.array([0.584, 0.4, 0.146]))


def test_graph_replay_matches_eager_launches():
    g = _dam("cuda", 12, use_graph=True)
    e = _dam("cuda", 12, use_graph=False)
    assert g._graphs
    np.testing.assert_allclose(g.positions(), e.positions(), atol=1e-3)


def test_cuda_runs_repeat():
    a, b = _dam("cuda", 12), _dam("cuda", 12)
    diff = np.abs(a.positions() - b.positions()).max()
    print(f"max position difference between two CUDA runs: {diff:.3e} m")
    assert diff < 1e-3


def test_each_substep_count_gets_its_own_graph():
    # a fast block: the CFL count rises after the first frame and falls as the block slows at the wall
    raw = {
        "name": "fast",
        "simulation": {"fps": 60, "substeps": 2, "iterations": 2},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [0.6, 0.3, 0.12]},
        "particles": {"radius": 0.01},
        "fluid": [{"material": "water", "lower": [0.05, 0.0, 0.0], "upper": [0.17, 0.12, 0.12],
                   "velocity": [6.0, 0.0, 0.0]}],
    }
    from pbf_warp.scene import scene_from_dict

    def run(use_graph):
        sim = pbf.Simulator(scene_from_dict(raw, "fast"), device="cuda", use_graph=use_graph)
        for _ in range(12):
            sim.step()
        return sim

    g, e = run(True), run(False)
    assert len(set(g.substep_history)) >= 2 and set(g._graphs) == set(g.substep_history[1:])
    assert g.substep_history == e.substep_history
    np.testing.assert_allclose(g.positions(), e.positions(), atol=1e-3)


def test_cuda_runs_repeat_bitwise():
    a, b = _dam("cuda", 12), _dam("cuda", 12)
    same = np.array_equal(a.positions(), b.positions()) and np.array_equal(a.velocities(), b.velocities())
    print(f"two CUDA runs bitwise equal: {same}")
    assert same


@pytest.mark.parametrize("pinned", ["1", "0"])
def test_export_from_cuda_writes_each_frame_as_handed_over(tmp_path, monkeypatch, pinned):
    """From a CUDA device the exporter's slots are page-locked (pbf_warp.pinned) and each frame's copy runs
    asynchronously, handed to the writers a frame later; every frame on disk must still be, bit for bit, the one
    handed over, not a later one's (the next frame's kernels run after the copy in stream order). The same with
    PBF_WARP_EXPORT_PINNED=0 (pageable slots, each copy waited for)."""
    import warp as wp
    from pxr import Usd, UsdGeom

    monkeypatch.setenv("PBF_WARP_EXPORT_PINNED", pinned)
    sim = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.008}), device="cuda")
    snaps = {}
    path = tmp_path / "d.usd"
    with pbf.UsdExporter(path, fps=60, writers=2) as usd:
        for _ in range(8):
            sim.step()
            usd.write_frame(sim)
            # device-side copies, in stream order after the export's: read back only at the end, so that nothing
            # synchronises the host between the frames
            snaps[sim.frame] = {k: wp.clone(a) for k, a in sim.export_arrays().items()}
            assert usd.pinned == (pinned == "1")
    stage = Usd.Stage.Open(str(path))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid"))
    rho = pts.GetPrim().GetAttribute("primvars:density")
    assert sorted(snaps) == [int(t) for t in pts.GetPointsAttr().GetTimeSamples()]
    for k, s in snaps.items():
        np.testing.assert_array_equal(np.asarray(pts.GetPointsAttr().Get(k), np.float32), s["x"].numpy())
        np.testing.assert_array_equal(np.asarray(pts.GetVelocitiesAttr().Get(k), np.float32), s["v"].numpy())
        np.testing.assert_array_equal(np.asarray(rho.Get(k), np.float32), s["rho"].numpy())


def test_cuda_several_materials_mark_the_interface_and_agree_with_the_cpu():
    # the several-material passes on CUDA: oil on water moves as on the CPU, and the particles they mark as beside
    # another material (kernels/pbf.py neighbor_passes' interface_mark) are exactly those a brute-force reading of
    # the lists finds (the lists are slot-major there)
    sims = {}
    for device in ("cpu", "cuda"):
        sim = pbf.Simulator(pbf.load_scene("oil_water", overrides={"particles.radius": 0.008}), device=device)
        for _ in range(12):
            sim.step()
        sims[device] = sim
    sim = sims["cuda"]
    assert sim.model.multiphase and sim.solver.passes.interface_mark and sims["cpu"].solver.passes.interface_mark
    n = sim.particle_count
    expected = interface_mark_expected(sim)
    assert 0 < expected.sum() < n
    np.testing.assert_array_equal(sim.solver.neighbors.mixed.numpy()[:n].astype(bool), expected)
    heights = {}
    for device, s in sims.items():
        x, ids = s.positions(), s.material_ids()
        heights[device] = [float(x[ids == k, 1].mean()) for k in range(len(s.material_names))]
    print(f"oil_water r = 8 mm, 12 frames: mean heights by material cpu {heights['cpu']}, cuda {heights['cuda']}")
    for hc, hg in zip(heights["cpu"], heights["cuda"]):
        assert abs(hc - hg) < 0.05 * hc
    assert abs(sims["cpu"].densities().mean() - sims["cuda"].densities().mean()) < 0.01 * 1000.0
