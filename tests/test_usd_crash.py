"""Crash safety: a run killed with SIGKILL at any moment leaves a stage that opens with every frame it finished."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from pbf_warp.export_bench import SyntheticFrames

SCRIPT = str(Path(sys.executable).parent / "pbf-warp")  # the console script installed beside this Python


def _finished_end(path: Path):
    """The root layer's end time code, read from disk now (not from a cached layer), or None if not there yet."""
    if not path.exists():
        return None
    return Sdf.Layer.OpenAsAnonymous(str(path)).endTimeCode


def _wait_for_frames(proc, path: Path, frames: int, timeout: float = 300.0) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        end = _finished_end(path)
        if end is not None and end >= frames:
            return end
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"{path}: fewer than {frames} frames after {timeout} s")


def _kill(proc):
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def _writer_pids(pid: int, count: int = 1) -> list[int]:
    """The `count` USD writer processes that process `pid` started (pbf_warp.usd_writer)."""
    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children += (task / "children").read_text().split()
    writers = [int(c) for c in children if b"serve_child" in Path(f"/proc/{c}/cmdline").read_bytes()]
    assert len(writers) == count, children
    return writers


def _writer_pid(pid: int) -> int:
    return _writer_pids(pid)[0]


def _ended(pid: int) -> bool:
    """The process has exited (a zombie that nobody reaps counts as exited)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def _wait_until_ended(pid: int, timeout: float = 120.0):
    t0 = time.monotonic()
    while not _ended(pid):
        assert time.monotonic() - t0 < timeout, f"the writer process {pid} outlived its parent by {timeout} s"
        time.sleep(0.05)


def _check_stage(path: Path, at_least: float, particle_count: int | None = None):
    """The stage opens, names every frame from 0 on, and each of them holds a whole frame."""
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    if hasattr(stage, "GetCompositionErrors"):
        assert list(stage.GetCompositionErrors()) == []
    end = stage.GetEndTimeCode()
    assert stage.GetStartTimeCode() == 0.0 and end >= at_least
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid"))
    assert pts.GetPointsAttr().GetTimeSamples() == [float(k) for k in range(int(end) + 1)]
    counts = {len(pts.GetPointsAttr().Get(k)) for k in range(int(end) + 1)}
    counts |= {len(pts.GetVelocitiesAttr().Get(k)) for k in range(int(end) + 1)}
    assert len(counts) == 1 and (particle_count is None or counts == {particle_count})
    return stage, pts, int(end)


def test_sigkill_of_a_real_run_keeps_every_finished_frame(tmp_path):
    out = tmp_path / "killed.usd"
    proc = subprocess.Popen(
        [SCRIPT, "run", "dam_break", "--frames", "100000", "--set", "particles.radius=0.01", "--out", str(out),
         "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path,
    )
    try:
        seen = _wait_for_frames(proc, out, 3)
        writer = _writer_pid(proc.pid)
        time.sleep(np.random.default_rng().uniform(0.0, 0.3))  # somewhere inside a frame
    finally:
        _kill(proc)
    _check_stage(out, at_least=seen)
    _wait_until_ended(writer)  # the writer process does not outlive the run
    _, pts, end = _check_stage(out, at_least=seen)
    assert np.asarray(pts.GetPointsAttr().Get(end)).shape[1] == 3
    # nothing of a later frame is named: the last frame named is the last one whose layer is on disk
    frames = sorted(p.name for p in (tmp_path / "killed.frames").glob("frame.*.usdc"))
    assert frames[: end + 1] == [f"frame.{k:06d}.usdc" for k in range(end + 1)]


_WRITER = """
import sys
from pbf_warp.export_bench import SyntheticFrames
from pbf_warp.usd_export import UsdExporter
src = SyntheticFrames(int(sys.argv[2]))
with UsdExporter(sys.argv[1], fps=60, queue_size=2, writers=int(sys.argv[3])) as usd:
    while True:
        usd.write_frame(src)
        src.step()
"""


@pytest.mark.parametrize("writers", [1, 3])
@pytest.mark.parametrize("attempt", range(4))
def test_sigkill_at_random_moments_of_writing(attempt, writers, tmp_path):
    # the exporter alone, writing as fast as it can, so that the kill lands in the middle of writing a layer,
    # renaming it, or rewriting the root; every frame named must read back bit for bit. With several writers
    # the frames finish out of order, and the root must still name only frames whose layers are all on disk
    n = 20_000
    out = tmp_path / f"w{attempt}.usd"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(out), str(n), str(writers)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        seen = _wait_for_frames(proc, out, 1)
        pids = _writer_pids(proc.pid, writers)
        time.sleep(np.random.default_rng(attempt).uniform(0.05, 0.6))
    finally:
        _kill(proc)
    # the stage opens at once, while the writer processes may still be writing the frames handed to them ...
    _check_stage(out, at_least=seen, particle_count=n)
    # ... and they end by themselves, having written them, and nothing half-written is left
    for pid in pids:
        _wait_until_ended(pid)
    assert not list(tmp_path.rglob(".tmp-*"))
    _, pts, end = _check_stage(out, at_least=seen, particle_count=n)
    # every frame handed over was written and named: no layer on disk lies beyond the root's end
    on_disk = sorted(int(p.name.split(".")[1]) for p in (tmp_path / f"w{attempt}.frames").glob("frame.*.usdc"))
    assert on_disk == list(range(end + 1))
    src = SyntheticFrames(n)
    for k in range(end + 1):
        assert np.array_equal(np.asarray(pts.GetPointsAttr().Get(k), np.float32), src.positions()), k
        src.step()


@pytest.mark.parametrize("to", ["process", "group"])
def test_ctrl_c_writes_the_frames_handed_over_and_exits_130(to, tmp_path):
    # "group": as a terminal's Ctrl-C, to every process of the run's process group
    out = tmp_path / "interrupted.usd"
    proc = subprocess.Popen(
        [SCRIPT, "run", "dam_break", "--frames", "100000", "--set", "particles.radius=0.01", "--out", str(out),
         "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path, start_new_session=True,
    )
    try:
        seen = _wait_for_frames(proc, out, 2)
        (os.kill if to == "process" else os.killpg)(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    assert "kept" in err.decode()
    _check_stage(out, at_least=seen)
    assert not list(tmp_path.rglob(".tmp-*"))  # left cleanly: nothing half-written


def test_a_killed_writer_of_several_is_an_error_and_the_stage_keeps_what_was_named(tmp_path):
    from pbf_warp import usd_export

    out = tmp_path / "one_down.usd"
    src = SyntheticFrames(2000)
    usd = usd_export.UsdExporter(out, fps=60, writers=3, queue_size=1)
    with pytest.raises(usd_export.ExportError, match="writer process 1 ended unexpectedly \\(killed by SIGKILL\\)"):
        with usd:
            for _ in range(4):
                usd.write_frame(src)
                src.step()
            usd.flush()
            named = usd.frames_written
            victim = usd._queue.writers[1].proc
            os.kill(victim.pid, signal.SIGKILL)
            victim.wait(timeout=30)
            for _ in range(100):  # the next write_frame that hears of it raises
                usd.write_frame(src)
                src.step()
    # the frames named before the kill are there, every one of them whole; the root names no frame of the
    # killed writer's and none after it
    _, _, end = _check_stage(out, at_least=named - 1, particle_count=2000)
    assert end + 1 == usd.frames_written
