"""Kernel launches that use every CPU core.

A Warp CPU launch runs its threads one after another on the calling thread, but it releases the GIL while it
runs. So a launch of n threads can be split into contiguous ranges, each run on its own core. Every kernel launched
this way takes ``offset: int`` as its last input and starts with ``tid = wp.tid() + offset``. Outputs are written
per thread index, so the ranges never write to the same element and the result is bitwise the same as one launch,
whatever the number of workers or the ranges they take.

On x86-64 the split is native (kernels/handoff.py): the launch is packed once, its range cut into chunks, and the
calling thread and worker threads that poll in native code take chunks from a shared counter and call the kernel's
compiled entry point for each. Elsewhere, or where a launch does not fit that path, the ranges go to a pool of
Python threads, one range a thread.

On CUDA, and during graph capture, it is one ordinary launch with offset 0.
"""

from __future__ import annotations

import ctypes
import os
import platform
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from .kernels.handoff import (ARGS_MAX, BOUNDS_MAX, D_CHUNK, D_CHUNKS, D_COUNTER, D_COUNTS, D_ENTRY, D_EPOCH,
                              D_FINISHED, D_N, D_STOP, run_split)

# below this many threads a launch is not split: the pool's overhead would exceed the gain
MIN_SPLIT = 2048
# the native split's chunks: about this many a thread (more balance the threads better; each costs a few
# hundred nanoseconds), and at least MIN_CHUNK threads each
CHUNKS_PER_THREAD = 8
MIN_CHUNK = 512
# how long a worker polls for the next launch before it blocks: polls of a pause instruction (about 40-140 cycles
# each, so 1-5 ms); between the launches of a substep it never blocks, after the last one it stops spinning soon
WORKER_POLLS = 40000


def default_cpu_workers() -> int:
    """Worker threads for CPU launches: PBF_WARP_CPU_THREADS, else the cores this process may use."""
    env = os.environ.get("PBF_WARP_CPU_THREADS")
    if env:
        return max(1, int(env))
    return available_cores()


def available_cores() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def native_split_supported() -> bool:
    """Whether this machine takes the native split (x86-64, whose stores the descriptor's publication relies on)."""
    return platform.machine().lower() in ("x86_64", "amd64") and os.environ.get("PBF_WARP_NATIVE_SPLIT", "1") != "0"


class _NativeSplit:
    """The calling thread and `threads` polling workers running chunks of one launch (kernels/handoff.py)."""

    def __init__(self, device, threads: int):
        self.device = device
        self.desc = wp.zeros(D_COUNTS + threads + 1, dtype=wp.int64, device=device)
        self.result = wp.zeros(threads + 1, dtype=wp.int64, device=device)
        self.words = self.desc.numpy()  # the same memory
        self.epoch = 0
        self.threads = threads
        self.struct_types = {}  # (kernel, argument types) -> the ctypes struct of its packed arguments
        run_split.module.load(device, block_dim=1)
        self.main = wp.launch(run_split, 1, [self.desc, 0, 0, 0, 0], [self.result], device=device,
                              record_cmd=True)
        self.state = {"sleeping": 0}
        self.cond = threading.Condition()
        self.workers = [threading.Thread(target=_serve, daemon=True, name=f"pbf-warp-{w}",
                                         args=(run_split, self.desc, self.result, self.words, self.cond,
                                               self.state, w + 1, device))
                        for w in range(threads)]
        for t in self.workers:
            t.start()
        self._finalizer = weakref.finalize(self, _stop, self.words, self.cond, self.workers)

    def chunks_run(self) -> np.ndarray:
        """How many chunks each thread has run so far (the calling thread first)."""
        return self.words[D_COUNTS:].copy()

    def _pack(self, kernel, n: int, inputs: list, outputs: list):
        """The launch packed as Warp packs a CPU launch (warp's Launch and invoke): the entry point's address, the
        launch bounds and the argument struct; None where the launch does not fit this path."""
        cmd = wp.launch(kernel, n, [*inputs, 0], outputs, device=self.device, record_cmd=True)
        params = cmd.params  # the launch bounds, then each argument packed
        key = (kernel, tuple(type(p) for p in params[1:]))
        struct = self.struct_types.get(key)
        if struct is None:
            labels = [a.label for a in kernel.adj.args]
            if cmd.block_dim != 1 or len(labels) != len(params) - 1 or labels[len(inputs)] != "offset":
                return None
            struct = type("Args", (ctypes.Structure,), {"_fields_": list(zip(labels, key[1]))})
            if ctypes.sizeof(struct) > ARGS_MAX or ctypes.sizeof(params[0]) > BOUNDS_MAX or len(params[0].shape) != 1:
                return None  # (the chunks patch a one-dimensional launch's bounds)
            self.struct_types[key] = struct
        entry = ctypes.cast(cmd.hooks.forward, ctypes.c_void_p).value if cmd.hooks.forward else None
        return None if entry is None else (entry, params[0], struct(*params[1:]))

    def run(self, kernel, n: int, inputs: list, outputs: list) -> bool:
        """Run the launch in chunks over every thread; False (nothing run) where it does not fit this path, e.g.
        under a wp.Tape or a CPU graph capture (which record wp.launch's own launches only)."""
        if _recording(self.device):
            return False
        packed = self._pack(kernel, n, inputs, outputs)
        if packed is None:
            return False
        entry, bounds, args = packed
        threads = self.threads + 1
        chunk = max(MIN_CHUNK, -(-n // (threads * CHUNKS_PER_THREAD)))
        # the epoch stays below 2^30, so that the counter's upper half holds it (after a wrap a worker whose last
        # epoch it equals misses one launch: the other threads run it)
        e = self.epoch % (1 << 30) + 1
        w = self.words
        # the counter first: a worker still in the last launch can no longer take a chunk (kernels/handoff.py)
        w[D_COUNTER] = e << 32
        w[D_ENTRY:D_N] = (entry, ctypes.addressof(args), ctypes.sizeof(args), type(args).offset.offset,
                                ctypes.addressof(bounds), ctypes.sizeof(bounds), type(bounds).shape.offset,
                                type(bounds).size.offset)
        w[D_N], w[D_CHUNK], w[D_CHUNKS] = n, chunk, -(-n // chunk)
        w[D_FINISHED] = 0
        w[D_EPOCH] = e
        self.epoch = e
        done = False
        try:
            if self.state["sleeping"]:
                with self.cond:
                    self.cond.notify_all()
            self.main.launch()  # returns once every chunk is done, whoever ran it
            done = True
        finally:
            if not done:  # interrupted (Ctrl-C) after publishing: still finish the launch before its structs go
                self.main.launch()
        return True

    def close(self):
        self._finalizer()


def _serve(kernel, desc, result, words, cond, state, slot, device):
    """A worker thread: serve launches in native code; block while none comes."""
    cmd = wp.launch(kernel, 1, [desc, 1, int(words[D_EPOCH]), WORKER_POLLS, slot], [result], device=device,
                    record_cmd=True)
    seen = int(words[D_EPOCH])
    res = result.numpy()
    while True:
        cmd.set_param_at_index(2, seen)
        cmd.launch()
        seen = int(res[slot])
        if seen < 0:
            return
        with cond:
            state["sleeping"] += 1
            while words[D_EPOCH] == seen and not words[D_STOP]:
                cond.wait(0.1)
            state["sleeping"] -= 1


def _recording(device) -> bool:
    """Whether Warp records this device's launches now (a wp.Tape, or a CPU graph capture in warp-lang 1.19)."""
    from warp._src import context

    capture = getattr(context, "_get_apic_capture_for_device", None)
    return getattr(context.runtime, "tape", None) is not None or (capture is not None and capture(device) is not None)


def _stop(words, cond, workers):
    words[D_STOP] = 1
    with cond:
        cond.notify_all()
    if threading.current_thread() in workers:
        return  # the garbage collector ran this on a worker (perhaps inside its `with cond`): the daemons end alone
    for t in workers:
        t.join()


class Launcher:
    """``launcher(kernel, n, inputs, outputs)``: one launch on CUDA, split over worker threads on the CPU."""

    def __init__(self, device, workers: int | None = None):
        self.device = wp.get_device(device)
        self.workers = 1 if self.device.is_cuda else (workers or default_cpu_workers())
        self._pool = None
        self._native = None
        self._pid = os.getpid()
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="pbf-warp")
            # polling threads need a core each: with more workers than cores, the pool's blocking threads
            if native_split_supported() and self.workers <= available_cores():
                self._native = _NativeSplit(self.device, self.workers - 1)

    def __call__(self, kernel, n: int, inputs: list, outputs: list):
        # a forked child has none of its parent's threads: one launch on this one
        if self._pool is None or n < MIN_SPLIT or os.getpid() != self._pid:
            wp.launch(kernel, n, [*inputs, 0], outputs, device=self.device)
            return
        if self._native is not None and self._native.run(kernel, n, inputs, outputs):
            return
        k = self.workers
        bounds = [n * w // k for w in range(k + 1)]
        # ranges 1 .. k-1 go to the pool, range 0 runs here: the calling thread works instead of waiting
        futures = [
            self._pool.submit(
                wp.launch, kernel, bounds[w + 1] - bounds[w], [*inputs, bounds[w]], outputs, device=self.device
            )
            for w in range(1, k)
            if bounds[w + 1] > bounds[w]
        ]
        try:
            wp.launch(kernel, bounds[1], [*inputs, 0], outputs, device=self.device)
        finally:
            for f in futures:
                f.result()

    def close(self):
        if self._native is not None:
            self._native.close()
            self._native = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
