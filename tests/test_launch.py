"""The CPU's split launches (pbf_warp.launch): the native split and the pool give what one launch gives."""

import threading

import numpy as np
import pytest
import warp as wp

import pbf_warp as pbf
from pbf_warp.launch import MIN_SPLIT, Launcher, available_cores, native_split_supported

native = pytest.mark.skipif(not native_split_supported() or available_cores() < 2,
                            reason="the native split needs x86-64 and two cores")


@wp.struct
class Coefficients:
    a: float
    table: wp.array(dtype=float)


@wp.kernel
def affine(x: wp.array(dtype=float), c: Coefficients, k: int, offset: int, out: wp.array(dtype=float)):
    i = wp.tid() + offset
    out[i] = c.a * x[i] + c.table[i % 3] + float(k)


@wp.kernel
def start_named(x: wp.array(dtype=float), start: int, out: wp.array(dtype=float)):  # its offset under another name
    i = wp.tid() + start
    out[i] = 2.0 * x[i]


def _inputs(n):
    x = wp.array(np.linspace(-1.0, 1.0, n, dtype=np.float32), device="cpu")
    c = Coefficients()
    c.a = 1.5
    c.table = wp.array([0.25, -0.5, 4.0], dtype=float, device="cpu")
    return x, c


@native
@pytest.mark.parametrize("n", [MIN_SPLIT, 10_007, 200_000])
def test_native_split_gives_one_launch_and_runs_on_both_threads(n):
    x, c = _inputs(n)
    want = wp.zeros(n, dtype=float, device="cpu")
    wp.launch(affine, n, [x, c, 7, 0], [want], device="cpu")
    launch = Launcher("cpu", 2)
    assert launch._native is not None
    got = wp.full(n, np.nan, dtype=float, device="cpu")
    before = launch._native.chunks_run()
    for _ in range(50):
        launch(affine, n, [x, c, 7], [got])
    ran = launch._native.chunks_run() - before
    np.testing.assert_array_equal(got.numpy(), want.numpy())
    chunks = -(-n // max(512, -(-n // 16)))
    assert ran.sum() == 50 * chunks  # every chunk once, by one thread or the other
    if n >= 100_000:  # long enough for the worker to take some (a launch of 2048 can end before it wakes)
        assert ran[1] > 0
    workers = launch._native.workers
    launch.close()
    assert not any(t.is_alive() for t in workers)


def test_a_launch_the_native_split_cannot_take_goes_to_the_pool():
    # the native split patches the argument named offset; a kernel that names it otherwise is split by the pool
    n = 5000
    x, _ = _inputs(n)
    launch = Launcher("cpu", 2)
    out = wp.zeros(n, dtype=float, device="cpu")
    if launch._native is not None:
        assert launch._native._pack(start_named, n, [x], [out]) is None
    launch(start_named, n, [x], [out])
    np.testing.assert_array_equal(out.numpy(), 2.0 * x.numpy())
    launch.close()


@native
def test_dam_break_is_the_same_with_the_native_split_and_one_thread(monkeypatch):
    def run(workers):
        monkeypatch.setenv("PBF_WARP_CPU_THREADS", str(workers))
        sim = pbf.Simulator(pbf.load_scene("dam_break", overrides={"particles.radius": 0.006}), device="cpu")
        assert (sim.solver.launch._native is not None) == (workers == 2)
        for _ in range(4):
            sim.step()
        ran = sim.solver.launch._native.chunks_run() if workers == 2 else None
        return sim.positions(), sim.velocities(), ran

    (x1, v1, _), (x2, v2, ran) = run(1), run(2)
    assert np.array_equal(x1, x2) and np.array_equal(v1, v2)
    assert ran[0] > 0 and ran[1] > 0


def test_worker_threads_stop_when_the_launcher_goes():
    if not native_split_supported() or available_cores() < 2:
        pytest.skip("the native split needs x86-64 and two cores")
    launch = Launcher("cpu", 2)
    workers = launch._native.workers
    assert all(t.is_alive() for t in workers)
    del launch  # the finalizer stops them (no reference cycle holds the launcher)
    for t in workers:
        t.join(timeout=5.0)
    assert not any(t.is_alive() for t in workers)
    assert not any(t.name.startswith("pbf-warp-") and t in workers for t in threading.enumerate())


@wp.kernel
def increment(offset: int, out: wp.array(dtype=int)):  # not idempotent: a chunk run twice shows
    i = wp.tid() + offset
    out[i] = out[i] + 1


@native
def test_native_split_survives_many_quick_launches():
    # thousands of small launches back to back, so that the worker is often late to a launch the calling thread
    # has already finished: every chunk of every launch still runs exactly once (a late worker once took a chunk of
    # the next launch away, and that launch waited forever; another ordering let it run chunks of the next launch
    # twice), and no launch returns before its chunks are done
    sizes = [MIN_SPLIT, 20_000]
    launch = Launcher("cpu", 2)
    outs = {n: wp.zeros(n, dtype=int, device="cpu") for n in sizes}
    chunks = {n: -(-n // max(512, -(-n // 16))) for n in sizes}
    failure = []
    rounds = 3000

    def hammer():
        try:
            before = launch._native.chunks_run()
            for k in range(rounds):
                for n in sizes:
                    launch(increment, n, [], [outs[n]])
                if k % 500 == 499:
                    for n in sizes:
                        np.testing.assert_array_equal(outs[n].numpy(), k + 1)
            ran = launch._native.chunks_run() - before
            assert ran.sum() == rounds * sum(chunks.values()), (ran, rounds * sum(chunks.values()))
        except Exception as e:  # reported below
            failure.append(e)

    t = threading.Thread(target=hammer, daemon=True)
    t.start()
    t.join(timeout=120.0)
    assert not t.is_alive(), "a split launch never finished"
    assert not failure, failure
    launch.close()


def test_a_forked_child_launches_on_its_own_thread():
    # a forked child has none of its parent's worker threads: its launches run whole on the calling thread
    import os

    n = 5000
    x, c = _inputs(n)
    launch = Launcher("cpu", 2)
    launch(affine, n, [x, c, 1], [wp.zeros(n, dtype=float, device="cpu")])  # the parent's threads are up
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: a split launch must finish and give the one-launch numbers
        ok = 0
        try:
            got = wp.zeros(n, dtype=float, device="cpu")
            launch(affine, n, [x, c, 3], [got])
            want = wp.zeros(n, dtype=float, device="cpu")
            wp.launch(affine, n, [x, c, 3, 0], [want], device="cpu")
            ok = int(np.array_equal(got.numpy(), want.numpy()))
        finally:
            os.write(write, bytes([ok]))
            os._exit(0)
    os.close(write)
    answer = os.read(read, 1)
    os.waitpid(pid, 0)
    assert answer == b"\x01"
    launch.close()
