"""Stability guards (CFL substeps, speed clamp, NaN detection, energy), checkpoints and resume, output safety
on a full disk, and the memory check."""

import errno
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from pxr import Usd, UsdGeom

import pbf_warp as pbf
from helpers import merge, tank_scene
from pbf_warp import checkpoint, memory, usd_export
from pbf_warp.cli import main
from pbf_warp.scene import SceneError, scene_from_dict
from pbf_warp.simulator import DivergenceError

SMALL = ["--set", "particles.radius=0.01"]  # dam_break with 686 particles


def _stream(scene_raw_changes=None, velocity=(0.0, 0.0, 0.0), **simulation):
    """A 6 x 6 x 6 block of water (r = 1 cm) in a long box, moving along x."""
    raw = {
        "name": "stream",
        "simulation": {"fps": 60, "substeps": 2, "iterations": 2, **simulation},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [2.0, 0.3, 0.12]},
        "particles": {"radius": 0.01},
        "fluid": [{"material": "water", "lower": [0.05, 0.0, 0.0], "upper": [0.17, 0.12, 0.12],
                   "velocity": list(velocity)}],
    }
    return scene_from_dict(merge(raw, scene_raw_changes or {}), "stream")


# ---------------------------------------------------------------------------------------------- stability


def test_cfl_takes_more_substeps_when_particles_are_fast():
    sim = pbf.Simulator(_stream(velocity=(6.0, 0.0, 0.0)), device="cpu")
    h, p = sim.model.smoothing_radius, sim.params
    # the first frame has no speeds measured yet: the scene's count
    sim.step()
    assert sim.substep_history == [2]
    v = sim.max_speed
    assert v > 5.0
    wanted = math.ceil((v + 9.81 / 60) / 60 / (0.4 * h))
    assert sim.substeps == wanted > 2
    sim.step()
    assert sim.substep_history[-1] == wanted
    # with that count a particle at the measured speed moves at most cfl h per substep
    assert (v + 9.81 / 60) * sim.frame_dt / wanted <= p.cfl * h
    # a larger fraction needs fewer, and max_substeps caps the count (and says so)
    loose = pbf.Simulator(_stream(velocity=(6.0, 0.0, 0.0), cfl=0.8), device="cpu")
    loose.step()
    assert loose.substeps < wanted
    capped = pbf.Simulator(_stream(velocity=(6.0, 0.0, 0.0), max_substeps=3), device="cpu")
    capped.step()
    assert capped.substeps == 3 and capped.substeps_capped == 1


def test_slow_flow_keeps_the_scene_substeps():
    sim = pbf.Simulator(_stream(), device="cpu")
    for _ in range(3):
        sim.step()
    assert sim.substep_history == [2, 2, 2]


def test_max_speed_clamps_every_particle():
    sim = pbf.Simulator(_stream(velocity=(6.0, 0.0, 0.0), max_speed=1.5), device="cpu")
    sim.step()
    speed = np.linalg.norm(sim.velocities(), axis=1)
    assert speed.max() <= 1.5 * (1 + 1e-6) and speed.max() > 1.4
    sim.step()  # the largest speed of a frame includes the state it starts from: the 6 m/s of the first
    assert sim.max_speed <= 1.5 * (1 + 1e-6) and sim.substeps == 2


@pytest.mark.parametrize("where", ["velocity", "position"])
def test_nan_is_caught_at_the_frame_end(where):
    # a NaN position is clamped back onto a wall by the collision projection (min / max drop NaN), so it looks
    # finite afterwards; it survives in the warm-start lambda sum, which the guard checks too
    sim = pbf.Simulator(_stream(), device="cpu")
    sim.step()
    arr = sim.state.particle_v if where == "velocity" else sim.state.particle_x
    a = arr.numpy()
    a[17] = np.nan
    arr.assign(a)
    with pytest.raises(DivergenceError, match="frame 2") as info:
        sim.step()
    assert info.value.frame == 2 and sim.frame == 1  # frame 1 is the last good one
    assert "simulation.substeps" in str(info.value) and "simulation.max_speed" in str(info.value)


def test_divergence_exits_1_naming_the_frame_and_keeps_the_good_frames(tmp_path, capsys, monkeypatch):
    real = pbf.Simulator.step

    def step(self):  # the state goes bad during frame 3
        if self.frame == 2:
            v = self.state.particle_v.numpy()
            v[5] = np.inf
            self.state.particle_v.assign(v)
        return real(self)

    monkeypatch.setattr(pbf.Simulator, "step", step)
    out = tmp_path / "d.usd"
    assert main(["run", "dam_break", "--frames", "6", *SMALL, "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame 3" in err[0] and "diverged" in err[0] and "Try" in err[0]
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid")).GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]


def _energy(sim, m):
    x = sim.positions().astype(np.float64)
    v = sim.velocities().astype(np.float64)
    g = np.asarray(sim.params.gravity, np.float64)
    return 0.5 * (m * (v * v).sum(1)).sum() - (m * (x @ g)).sum()


def _worst_energy_gain(overrides, frames):
    sim = pbf.Simulator(pbf.load_scene("dam_break", overrides=overrides), device="cpu")
    m = sim.model.particle_mass.numpy().astype(np.float64)
    e0 = _energy(sim, m)
    worst = -np.inf
    for _ in range(frames):
        sim.step()
        worst = max(worst, (_energy(sim, m) - e0) / e0)
    return worst


def test_closed_dam_break_never_gains_energy():
    # kinetic + potential energy (from the floor) of the whole run, collapse, impact, slosh and settling
    assert _worst_energy_gain({"particles.radius": 0.01}, 150) < 0.005


def test_closed_dam_break_never_gains_energy_with_more_substeps():
    # the push-out of wrongly over-dense edge particles grew as 1 / dt^2 (+1.8 % at 8 substeps) until the wall
    # term subtracted the quarter-space that both walls of an edge count (pbf_warp.sph.edge_tables)
    assert _worst_energy_gain({"particles.radius": 0.01, "simulation.substeps": 8}, 3) < 0.005


# ---------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_holds_everything_that_carries_between_frames(tmp_path):
    scene = pbf.load_scene("dam_break", overrides={"particles.radius": 0.01})
    a = pbf.Simulator(scene, device="cpu")
    for _ in range(5):
        a.step()
    path = checkpoint.save(a, tmp_path / "c.npz", end_frame=10, every=5)
    loaded, data = checkpoint.load(path)
    assert loaded == scene
    b = pbf.Simulator(loaded, device="cpu")
    checkpoint.restore(b, data)
    c = pbf.Simulator(loaded, device="cpu")  # the same, but without the warm-start state
    checkpoint.restore(c, data)
    c.solver.lam_acc.zero_()
    for _ in range(3):
        a.step(), b.step(), c.step()
    assert b.frame == a.frame == 8
    assert np.array_equal(a.positions(), b.positions()) and np.array_equal(a.velocities(), b.velocities())
    assert not np.array_equal(a.positions(), c.positions())  # lam_acc is state: leaving it out shows


def _stage_frames(path):
    stage = Usd.Stage.Open(str(path))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid"))
    times = pts.GetPointsAttr().GetTimeSamples()
    return times, [(np.asarray(pts.GetPointsAttr().Get(t)), np.asarray(pts.GetVelocitiesAttr().Get(t))) for t in times]


def _assert_same_stage(a, b):
    ta, fa = _stage_frames(a)
    tb, fb = _stage_frames(b)
    assert ta == tb
    for t, (xa, va), (xb, vb) in zip(ta, fa, fb):
        assert np.array_equal(xa, xb) and np.array_equal(va, vb), f"frame {t}"


def test_resume_from_an_older_checkpoint_is_bitwise_an_uninterrupted_run(tmp_path, capsys):
    ref, out = tmp_path / "ref.usd", tmp_path / "run.usd"
    assert main(["run", "dam_break", "--frames", "8", *SMALL, "--out", str(ref), "--quiet"]) == 0
    assert main(["run", "dam_break", "--frames", "3", *SMALL, "--out", str(out), "--quiet",
                 "--checkpoint-every", "3"]) == 0
    ckpt = checkpoint.checkpoint_path(out)
    shutil.copy(ckpt, tmp_path / "at3.npz")
    assert main(["run", "--resume", str(out), "--frames", "6", "--quiet"]) == 0
    assert _stage_frames(out)[0] == [float(k) for k in range(7)]
    # back to the checkpoint of frame 3, with frames 4-6 on disk: they are replaced
    shutil.copy(tmp_path / "at3.npz", ckpt)
    assert main(["run", "--resume", str(out), "--frames", "8", "--quiet"]) == 0
    _assert_same_stage(ref, out)
    assert not list(tmp_path.rglob(".tmp-*"))


def test_resume_needs_a_checkpoint_and_takes_no_scene(tmp_path):
    out = tmp_path / "x.usd"
    assert main(["run", "dam_break", "--frames", "1", *SMALL, "--out", str(out), "--quiet"]) == 0
    r = subprocess.run([sys.executable, "-m", "pbf_warp.cli", "run", "--resume", str(out)], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 2 and "checkpoint" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert main(["run", "dam_break", "--resume", str(out)]) == 2


# ---------------------------------------------------------------------------------------------- signals

SCRIPT = str(Path(sys.executable).parent / "pbf-warp")


@pytest.mark.parametrize("signame,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_finishes_the_frame_keeps_every_frame_and_resumes_bitwise(signame, code, tmp_path):
    import signal

    from test_usd_crash import _check_stage, _wait_for_frames

    out = tmp_path / "s.usd"
    env = {**os.environ, "PBF_WARP_CPU_THREADS": "1"}
    proc = subprocess.Popen([SCRIPT, "run", "dam_break", "--frames", "100000", *SMALL, "--out", str(out), "--quiet",
                             "--checkpoint-every", "1000"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            cwd=tmp_path, env=env)
    try:
        seen = _wait_for_frames(proc, out, 3)
        os.kill(proc.pid, getattr(signal, signame))
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = err.decode()
    assert proc.returncode == code, err
    assert "kept" in err and "--resume" in err
    _, _, end = _check_stage(out, at_least=seen)
    assert not list(tmp_path.rglob(".tmp-*"))
    # the checkpoint is at the last frame finished, and the run goes on from there as if never stopped
    _, data = checkpoint.load(checkpoint.checkpoint_path(out))
    assert int(data["frame"]) == end
    assert main(["run", "--resume", str(out), "--frames", str(end + 2), "--quiet"]) == 0
    ref = tmp_path / "ref.usd"
    assert main(["run", "dam_break", "--frames", str(end + 2), *SMALL, "--out", str(ref), "--quiet"]) == 0
    _assert_same_stage(ref, out)


# ---------------------------------------------------------------------------------------------- output


def test_a_full_disk_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    real = usd_export._StageWriter._write_clip

    def failing(self, t, layer):
        if t == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.frames_dir / "frame.000002.usdc"))
        return real(self, t, layer)

    monkeypatch.setattr(usd_export._StageWriter, "_write_clip", failing)
    monkeypatch.setattr(usd_export, "DEFAULT_WRITER", "thread")  # a patch reaches only a writer in this process
    out = tmp_path / "f.usd"
    assert main(["run", "dam_break", "--frames", "20", *SMALL, "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and str(out) in err[0]
    assert _stage_frames(out)[0] == [0.0, 1.0]


def test_a_real_full_disk(tmp_path):
    # a 300 kB tmpfs (needs root; skipped elsewhere): USD's own error on a full disk becomes the same one line
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        r = subprocess.run([SCRIPT, "run", "dam_break", "--frames", "100", *SMALL, "--out", str(mnt / "x.usd"),
                            "--quiet"], capture_output=True, text=True, timeout=600)
        assert r.returncode == 1, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in r.stderr
        assert not list(mnt.rglob(".tmp-*"))  # the truncated layer was removed
        frames = len(list((mnt / "x.frames").glob("frame.*.usdc")))
        assert frames >= 2 and _stage_frames(mnt / "x.usd")[0] == [float(k) for k in range(frames)]
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# ---------------------------------------------------------------------------------------------- memory


@pytest.mark.parametrize("several", [False, True], ids=["one material", "oil on water"])
def test_memory_estimate_matches_what_is_allocated(several):
    scene = pbf.load_scene("oil_water") if several else tank_scene(7, 6, 5)
    sim = pbf.Simulator(scene, device="cpu")
    assert sim.model.multiphase == several
    n = sim.particle_count
    total = 0
    seen = set()
    for obj in (sim.state, sim.model, sim.solver, sim.solver.neighbors, sim.model.particles, sim.solver.particles):
        for value in vars(obj).values() if hasattr(obj, "__dict__") else ():
            if isinstance(value, wp.array) and value.shape[0] == n and id(value) not in seen:
                seen.add(id(value))
                total += value.capacity
    for name in ("count", "index"):
        a = getattr(sim.solver.neighbors, name)
        if id(a) not in seen:
            seen.add(id(a))
            total += a.capacity
    device = wp.get_device("cpu")
    listed = memory.bytes_per_particle(64, device) - memory.HASH_GRID_BYTES - memory.HOST_MODEL_BYTES
    if several:
        listed += memory.SEVERAL_MATERIAL_BYTES
    assert total == listed * n
    cells = sim.solver.cells  # the neighbour search's sort keys and particle ids
    assert cells.key.capacity + cells.point_id.capacity == memory.HASH_GRID_BYTES * n
    # and the Model's host copies
    assert sim.model.initial_positions.nbytes + sim.model.initial_velocities.nbytes == memory.HOST_MODEL_BYTES * n


def test_more_materials_than_a_byte_holds_are_refused(monkeypatch, tmp_path):
    # the several-material passes read each neighbour's material from one byte (Neighbors.material): a scene with
    # more materials than model.MAX_MATERIALS is refused with its file and key, here with the limit lowered to 1
    from pbf_warp import model

    monkeypatch.setattr(model, "MAX_MATERIALS", 2)  # the bound itself is allowed
    assert pbf.Simulator(pbf.load_scene("oil_water"), device="cpu").model.multiphase
    monkeypatch.setattr(model, "MAX_MATERIALS", 1)
    with pytest.raises(pbf.SceneError, match=r"oil_water\.toml: materials: the blocks use 2 materials"):
        pbf.Simulator(pbf.load_scene("oil_water"), device="cpu")
    assert main(["run", "oil_water", "--frames", "1", "--out", str(tmp_path / "m.usd")]) == 2
    assert not (tmp_path / "m.usd").exists()


def test_a_scene_too_large_is_refused_before_allocation(monkeypatch, tmp_path):
    monkeypatch.setattr(memory, "available_bytes", lambda device: 10_000_000)
    scene = pbf.load_scene("dam_break", overrides={"particles.radius": 0.003})  # 27,540 particles
    with pytest.raises(memory.SceneTooLarge, match="bytes per particle") as info:
        pbf.Simulator(scene, device="cpu")
    assert "particles.radius" in str(info.value) and "GB" in str(info.value)
    assert main(["run", "dam_break", "--set", "particles.radius=0.003", "--out", str(tmp_path / "m.usd")]) == 2
    assert not (tmp_path / "m.usd").exists()


def test_exporting_from_cuda_counts_the_frame_copies():
    # a CUDA run that exports copies each frame on the device first (pbf_warp.usd_export, 28 bytes a particle):
    # Simulator.run checks the room for them before the first frame; the CPU exports from its own arrays
    class FakeCuda:
        is_cuda = True

        def __str__(self):
            return "cuda:0"

    scene = pbf.load_scene("dam_break")
    need = memory.check_export(scene, 1_000_000, FakeCuda(), available=10**9)
    assert need == 1_000_000 * memory.EXPORT_STAGING_BYTES == 28_000_000
    with pytest.raises(memory.SceneTooLarge, match="frame copies") as info:
        memory.check_export(scene, 1_000_000, FakeCuda(), available=need - 1)
    assert "particles.radius" in str(info.value) and "cuda:0" in str(info.value)
    assert memory.check_export(scene, 1_000_000, wp.get_device("cpu"), available=0) == 0


def test_an_absurd_lattice_is_refused_before_it_is_built():
    scene = pbf.load_scene("dam_break", overrides={"particles.radius": 1e-5})  # 1.6e13 particles
    with pytest.raises(memory.SceneTooLarge, match="lattice points"):
        pbf.Simulator(scene, device="cpu")


# ---------------------------------------------------------------------------------------------- deep water


def _column(deep, **simulation):
    """A column of water 8 x deep x 8 sites at rest (r = 4 mm) in a tank of its own footprint, 4 substeps."""
    r, w = 0.004, 8 * 0.008
    raw = {
        "name": "column",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, **simulation},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [w, 1.5 * deep * 2 * r, w]},
        "particles": {"radius": r},
        "fluid": [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [w, deep * 2 * r, w]}],
    }
    return scene_from_dict(raw, "column")


def test_depth_rule_takes_the_substeps_that_hold_deep_water():
    from pbf_warp.simulator import column_depth, depth_substeps

    # the depth is the deepest column's layers: a ball over a pool counts the ball and the pool, not the air between
    drop = pbf.Simulator(pbf.load_scene("drop"), device="cpu")
    assert column_depth(drop.model.initial_positions, (0.0, -9.81, 0.0), 0.004) == pytest.approx(0.160, abs=1e-9)
    # the fewest n with g D / (fps n)^2 / r^2 <= the limit
    n = depth_substeps(drop.model.initial_positions, (0.0, -9.81, 0.0), 0.004, 60, 0.5)
    assert 9.81 * 0.16 / (60 * n) ** 2 / 0.004**2 <= 0.5 < 9.81 * 0.16 / (60 * (n - 1)) ** 2 / 0.004**2
    # with the defaults the bundled scenes keep their 4 substeps, and the dam break at r = 2 mm (73 layers) takes
    # the 8 that its validation run was given
    assert pbf.Simulator(pbf.load_scene("dam_break"), device="cpu").depth_substeps == 4
    assert drop.depth_substeps <= 4
    fine = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.002}), device="cpu")
    assert fine.depth_substeps == 8 and fine.substeps == 8
    # a 60-layer column at rest: at the scene's 4 substeps (the rule off) it blows apart; the rule gives it 6 and it
    # stays at rest (benchmarks/deep_column.py; every 10 frames: 1.5 m/s rms at frame 10 without the rule)
    for limit, holds in ((0.0, False), (None, True)):
        sim = pbf.Simulator(_column(60, **({} if limit is None else {"max_depth_number": limit})), device="cpu")
        assert sim.substeps == (6 if holds else 4)
        top, rms = 0.0, 0.0
        for _ in range(12):
            sim.step()
            v = sim.velocities()
            rms = max(rms, float(np.sqrt((v**2).sum(1).mean())))
            top = max(top, float(sim.positions()[:, 1].max()))
        H = 60 * 0.008
        if holds:
            assert rms < 0.3 and top < H
        else:
            assert rms > 0.5 and top > 1.05 * H
