"""The command line: every bundled scene runs, and bad input gives one line, exit code 2, and no output."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pbf_warp as pbf
from helpers import CUDA
from pbf_warp.cli import main


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "pbf_warp.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def test_scenes_lists_every_bundled_scene(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert sorted(line.split()[0] for line in out) == sorted(pbf.bundled_scenes())
    assert all(len(line.split()) > 2 for line in out)  # a description follows each name


def test_info(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "warp" in out and "usd" in out and "numpy" in out and "cpu" in out


@pytest.mark.parametrize("scene", sorted(pbf.bundled_scenes()))
def test_every_bundled_scene_runs_two_frames(scene, tmp_path, capsys):
    out = tmp_path / f"{scene}.usd"
    assert main(["run", scene, "--frames", "2", "--out", str(out), "--quiet"]) == 0
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid")).GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]


SCRIPT = str(Path(sys.executable).parent / "pbf-warp")  # the console script installed beside this Python


def test_console_script_writes_default_output(tmp_path):
    r = subprocess.run([SCRIPT, "run", "dam_break", "--frames", "1", "--set", "particles.radius=0.01", "--quiet"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "dam_break.usd").is_file()
    # an existing output is kept unless --force
    r = subprocess.run([SCRIPT, "run", "dam_break", "--frames", "1", "--quiet"], capture_output=True, text=True,
                       cwd=tmp_path, timeout=600)
    assert r.returncode == 2 and "--force" in r.stderr


BAD_INPUT = [
    (["run", "no_such_scene"], "no_such_scene"),
    (["run", "dam_break", "--set", "simulation.iteratons=3"], "simulation.iteratons"),
    (["run", "dam_break", "--set", "simulation.iterations=0"], "simulation.iterations"),
    (["run", "dam_break", "--set", "particles.radius=-0.004"], "particles.radius"),
    (["run", "dam_break", "--set", "particles.radius=big"], "particles.radius"),
    (["run", "dam_break", "--set", "domain.upper=[0.1, -1, 0.1]"], "domain"),
    (["run", "dam_break", "--set", "fluid.0.material=lava"], "fluid[0].material"),
    (["run", "dam_break", "--set", "fluid.0.upper=[9, 9, 9]"], "fluid[0]"),
    (["run", "dam_break", "--set", "nonsense"], "--set"),
    (["run", "dam_break", "--frames", "many"], "--frames"),
    (["run", "dam_break", "--bogus-flag"], "--bogus-flag"),
    (["run", "dam_break", "--out", "/proc/forbidden/x.usd"], "/proc/forbidden/x.usd"),
    (["run", "dam_break", "--out", "result.txt"], "result.txt"),
    (["bench", "--export", "--writers", "0"], "--writers"),
    (["bench", "--export", "--writers", "2,x"], "--writers"),
    (["bench", "--overhead", "--writers", "2,4"], "--writers"),
    (["bench", "--overhead", "--rounds", "0"], "--rounds"),
    (["bench", "--writers", "2"], "--writers"),
    (["bench", "--export", "--solver-ms", "5"], "--solver-ms"),
    (["bench", "--export", "--writers", "2", "--solver-ms", "0"], "--solver-ms"),
] + ([] if CUDA else [(["run", "dam_break", "--device", "cuda"], "cuda")])


@pytest.mark.parametrize("args,needle", BAD_INPUT, ids=[" ".join(a[1:]) for a, _ in BAD_INPUT])
def test_bad_input_is_one_line_exit_2_and_no_output(args, needle, tmp_path):
    r = run_cli(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert needle in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_bad_scene_file_names_file_and_line(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text('name = "x"\n[simulation]\nfps = 60\nfps = 30\n')
    r = run_cli("run", str(p), cwd=tmp_path)
    assert r.returncode == 2 and "broken.toml" in r.stderr and "line 4" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_run_flatten_and_the_flatten_command(tmp_path):
    out = tmp_path / "d.usd"
    common = ["--frames", "2", "--set", "particles.radius=0.012", "--out", str(out), "--quiet"]
    assert main(["run", "dam_break", *common, "--flatten"]) == 0
    from pxr import Sdf, Usd, UsdGeom

    flat = tmp_path / "d.flat.usdc"
    layer = Sdf.Layer.OpenAsAnonymous(str(flat))
    assert layer.subLayerPaths == [] and layer.endTimeCode == 2.0
    stage = Usd.Stage.Open(layer)
    assert UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid")).GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]
    # the command: refuses to overwrite without --force, writes with it, and to --out
    r = run_cli("flatten", str(out), cwd=tmp_path)
    assert r.returncode == 2 and "--force" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert main(["flatten", str(out), "--force"]) == 0
    assert main(["flatten", str(out), "--out", str(tmp_path / "other.usdc")]) == 0
    assert (tmp_path / "other.usdc").is_file()


@pytest.mark.parametrize("args,needle", [
    (["flatten", "missing.usd"], "missing.usd"),
    (["flatten", "junk.usd"], "junk.usd"),
    (["flatten", "junk.usd", "--out", "x.usda"], "x.usda"),
])
def test_flatten_bad_input(args, needle, tmp_path):
    (tmp_path / "junk.usd").write_text("not a stage")
    r = run_cli(*args, cwd=tmp_path)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_leftover_frames_folder_counts_as_existing_output(tmp_path):
    (tmp_path / "out" / "dam_break.frames").mkdir(parents=True)
    r = run_cli("run", "dam_break", "--frames", "1", "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "dam_break.frames" in r.stderr and "--force" in r.stderr


def test_bench_reports_the_standard_workload(capsys):
    # the standard block at a small size: the figures come back for a machine to read, and they describe the workload
    # the issue asks for (a block on the rest lattice, 26 neighbours inside and fewer at its surface: 18.9 on average
    # at 1k, none dropped), with the baseline at the same count, the phases of a substep and the host's load
    import json

    assert main(["bench", "--sizes", "1k", "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    assert r["particles"] == 1000 and r["iterations"] == 4 and r["neighbor_overflow"] == 0
    assert 15.0 < r["mean_neighbors"] < 33.0
    assert r["ms_per_substep"] > 0.0 and r["cpu_ms_per_substep"] > 0.0 and r["bytes_per_particle"] > 0.0
    assert {"find_neighbors", "lambda", "delta", "vorticity", "confine_and_smooth"} <= set(r["phases_ms"])
    assert abs(r["baseline"]["particles"] - 1000) < 100 and r["baseline"]["ms_per_substep"] > 0.0
    assert r["device_model"].endswith("cores")  # the CPU named (test_bench_prints_the_performance_table_...)
    load = r["load_average"]
    assert load is None or (len(load) == 2 and all(x >= 0.0 for x in load))


def test_bench_prints_the_performance_table_with_the_machine_named(capsys):
    # the table the README's are made from: a row a size, every column filled, the CPU's model named above it
    from pbf_warp.bench import device_model

    model = device_model("cpu")
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [l.split(":", 1)[1].strip() for l in cpuinfo.read_text().splitlines() if l.lower().startswith("model name")]
        assert not names or model.startswith(names[0])
    assert model.endswith(f"{os.cpu_count()} cores")
    assert main(["bench", "--sizes", "1k"]) == 0
    out = capsys.readouterr().out
    assert f"pbf-warp bench on cpu: {model}; warp " in out
    table = [line for line in out.splitlines() if line.startswith("|")]
    assert len(table) == 3 and table[0].startswith("| particles | ms/substep | ns/particle | ns/neighbour pair")
    head, row = (line.strip("|").split("|") for line in (table[0], table[2]))
    assert len(head) == len(row) and row[0].strip() == "1,000" and all(c.strip() not in ("", "—") for c in row)
    assert float(row[1]) > 0 and row[5].strip() == "0"  # ms/substep; no list overflowed


def test_bench_export_reports_per_frame_cost(capsys):
    assert main(["bench", "--export", "--sizes", "2k", "--frames", "3", "--json"]) == 0
    import json

    (r,) = json.loads(capsys.readouterr().out)
    assert r["particles"] == 2000 and r["frames"] == 3
    assert r["write_ms"] > 0 and r["copy_ms"] > 0
    assert r["mb_per_frame"] > 2000 * 32 / 1e6  # points, velocities, density, speed: 32 bytes a particle


def test_bench_export_writers_reports_what_each_writer_count_sustains(capsys):
    assert main(["bench", "--export", "--writers", "1,2", "--sizes", "2k", "--frames", "3", "--solver-ms", "2",
                 "--json"]) == 0
    import json

    (r,) = json.loads(capsys.readouterr().out)
    assert r["particles"] == 2000 and [w["writers"] for w in r["by_writers"]] == [1, 2]
    for w in r["by_writers"]:
        assert w["frames"] >= 3 * w["writers"] + 1  # several frames a writer
        assert w["frames_per_s"] > 0 and w["mb_per_s"] > 0 and w["write_cpu_ms"] > 0 and w["tofile_ms"] > 0
        assert {"derive", "write"} <= set(w["parts_ms"]) <= {"derive", "copy", "layer", "write"}
        assert sum(w["parts_ms"].values()) <= w["write_ms"]
        assert w["copy_ms"] > 0 and w["frame_ms"] >= w["copy_ms"] + w["wait_ms"]
        assert w["solver_ms"] >= 2.0  # the stand-in's 1 ms waits, at least


def test_bench_overhead_compares_like_with_like(capsys):
    # the three configurations hold the same particles at the same substeps; the materials one is multi-phase
    from pbf_warp.overhead_bench import _scene

    bare, mats = pbf.Simulator(_scene(1000, False), device="cpu"), pbf.Simulator(_scene(1000, True), device="cpu")
    assert bare.particle_count == mats.particle_count and not bare.model.multiphase and mats.model.multiphase
    assert sorted(set(mats.material_names)) == ["oil", "water"]
    assert main(["bench", "--overhead", "--sizes", "1k", "--frames", "2", "--rounds", "2", "--json"]) == 0
    import json

    (r,) = json.loads(capsys.readouterr().out)
    assert r["particles"] == bare.particle_count and r["substeps_per_frame"] == 4 and r["rounds"] == 2
    assert set(r["ms_per_frame"]) == {"bare", "materials", "export"} and min(r["ms_per_frame"].values()) > 0
    # the slab stayed at rest, so every configuration did the same work frame after frame (a few cm/s at most)
    assert set(r["rms_speed"]) == set(r["ms_per_frame"]) and max(r["rms_speed"].values()) < 0.05
    assert r["rms_speed"]["export"] == r["rms_speed"]["bare"]  # the same simulation, only written out
    # where the time goes: the parts are timed inside each block, so (medians keep the order of the blocks' values)
    # none exceeds the block's time
    steps, parts, total = r["step_ms_per_frame"], r["export_parts_ms"], r["ms_per_frame"]
    assert set(steps) == set(total) and all(0 < steps[k] <= total[k] for k in total)
    assert set(parts) == {"write_frame", "slot_wait", "end_wait"} and min(parts.values()) >= 0
    assert parts["write_frame"] > 0 and parts["slot_wait"] <= parts["write_frame"]
    assert max(parts["write_frame"], parts["end_wait"]) < total["export"]


def test_run_with_several_writers_names_every_frame(tmp_path, capsys):
    # --writers N: the frames are written by N processes, and the stage still names all of them, in order
    from pxr import Usd, UsdGeom

    out = tmp_path / "w.usd"
    assert main(["run", "dam_break", "--frames", "6", "--set", "particles.radius=0.012", "--writers", "2",
                 "--out", str(out), "--quiet"]) == 0
    stage = Usd.Stage.Open(str(out))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 6.0)
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid")).GetPointsAttr()
    frames = [np.asarray(pts.Get(t)) for t in range(7)]
    assert all(f.shape == frames[0].shape for f in frames) and not np.array_equal(frames[0], frames[6])
    assert main(["run", "dam_break", "--writers", "0", "--out", str(tmp_path / "x.usd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--writers 0" in err[0] and not (tmp_path / "x.usd").exists()
