"""USD export: a crash-safe, bounded-memory animation of the particles, written beside the simulation.

The stage it writes (its layout, its contents, why a run killed at any moment leaves one that opens) is
described in ``pbf_warp.usd_stage``, whose ``_StageWriter`` the writers run.

**Bounded memory, apart from the simulation.** ``write_frame`` reads the simulator's arrays between frames and
copies each once (``Simulator.export_arrays()``, by ``wp.copy``) into one of ``writers x queue_size`` slots of
shared memory (fewer, but one per writer at least, where those would take more than a quarter of the memory
available); one of ``writers`` writer processes (``pbf_warp.usd_writer``) writes the frame's layer from the
slot (``usd_stage._LayerTemplate``; or Sdf builds it, and then the slot goes back before the write) and hands the
slot back, so that OpenUSD, which holds the GIL of the process it runs in
while it serialises a layer, never holds the simulation's. Layers are independent files, so the writers write
several frames at once, and finish them out of order: writer 0 alone rewrites the root, and only up to the
largest frame before which every frame is on disk (the others report each frame they finish to it). When the
writers fall behind, ``write_frame`` waits for a free slot, so a run of any length holds the slots and the frames
being written, and nothing of a frame once it is on disk. The writer processes end when the exporter closes, and
also when the simulation process dies, however it dies: they then write every frame that had been handed to
them, writer 0 names them once the others have ended, and they exit. ``writer="thread"`` runs the same writers
in threads of this process instead.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pxr import Sdf

from . import usd_writer
from .materials import COLOR_VELOCITY, default_speed_max
from .usd_stage import (  # noqa: F401  (frames_dir ... flatten: this module's API too, as before the split)
    _TMP_PREFIX, MANIFEST_NAME, STATIC_NAME, _Static, _stage_writer, _StageWriter, flatten, flattened_path,
    frame_file_name, frames_dir,
)


class ExportError(RuntimeError):
    """Writing the stage failed (the writer's error, e.g. a full disk, is the cause)."""


@dataclass
class ExportTimings:
    """Where export time goes [s], over ``frames`` frames. In the caller's (simulation) thread: ``copy``, reading
    the simulator's arrays straight into a shared-memory slot, and ``wait``, waiting for a free slot (only when
    the writers fall behind), with ``stall_max`` the longest that one ``write_frame`` took in all. In the writers:
    ``write`` (building the frame's layer, writing it and renaming it), ``write_max`` the slowest frame's write,
    summed over writers that work at the same time; ``bytes_written`` by the frame layers."""

    frames: int = 0
    copy: float = 0.0
    wait: float = 0.0
    stall_max: float = 0.0
    write: float = 0.0
    write_max: float = 0.0
    write_cpu: float = 0.0  # the CPU time of that work (the writers' threads), which a busy machine does not lengthen
    parts: dict = field(default_factory=dict)  # write's parts, usd_stage.FRAME_PARTS: derive (extent, speed,
    # colours), copy (into Vt arrays), layer (specs, samples), write (Sdf.Layer.Export to a temporary name, rename)
    bytes_written: int = 0
    root: float = 0.0  # in writer 0 (the sequencer): rewriting the root layer, over all its rewrites


WRITER_PROCESS = "process"
WRITER_THREAD = "thread"
DEFAULT_WRITER = WRITER_PROCESS  # what UsdExporter(writer=None) uses
MAX_DEFAULT_WRITERS = 8  # UsdExporter(writers=None) with writer processes: one per core but one, up to this many
SLOT_MEMORY_FRACTION = 0.25  # the shared slots take at most this fraction of the memory available at set-up


def default_writers(writer: str = WRITER_PROCESS) -> int:
    """How many writers UsdExporter(writers=None) starts: for writer processes one per core but one (left to the
    simulation's thread), at least 1 and at most MAX_DEFAULT_WRITERS (a 16-core GPU host: 8). Frame layers are
    independent files, so writers add up until the disk or the memory bandwidth binds; one that has no frame to
    write waits on its pipe and takes no core. 1 writer thread (threads share this process's GIL, which OpenUSD
    holds while it builds and serialises a layer, so more would not write faster)."""
    if writer == WRITER_THREAD:
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(MAX_DEFAULT_WRITERS, cores - 1))


def available_memory() -> int | None:
    """Bytes of memory available for new allocations (Linux's MemAvailable; else the physical memory), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def slot_count(writers: int, queue_size: int, frame_bytes: int, available: int | None) -> int:
    """The shared slots for frames of `frame_bytes`: writers x queue_size, fewer where those would take more than
    SLOT_MEMORY_FRACTION of the `available` memory [bytes], but never fewer than one per writer."""
    wanted = writers * queue_size
    if available is None or frame_bytes <= 0:
        return wanted
    return max(writers, min(wanted, int(SLOT_MEMORY_FRACTION * available) // frame_bytes))


class UsdExporter:
    """Write frames of a Simulator to a USD stage, frame by frame, from any loop::

        with pbf.UsdExporter("out/mine.usd", fps=60) as usd:
            usd.write_frame(sim)
            for _ in range(100):
                sim.step()
                usd.write_frame(sim)

    path: the root layer (``.usd``, ``.usda`` or ``.usdc``); an existing stage there is replaced. fps: frames
    per second, also the stage's time codes per second. queue_size: frames that may wait for each writer (the
    shared-memory slots are writers x queue_size frames, fewer where those would take more than
    SLOT_MEMORY_FRACTION of the memory available, never fewer than writers). writer: ``"process"`` (the default,
    ``DEFAULT_WRITER``),
    writer processes of their own, so that USD's work never holds this process's GIL; or ``"thread"``, threads of
    this process (for embedded Pythons that cannot start a child: there the simulation thread waits while USD
    serialises a layer). writers: how many write frame layers at once (default ``default_writers(writer)``:
    min(8, cores - 1) processes, 1 thread); writer 0 also rewrites the root, only ever up to the last frame
    before which every frame is on disk. All of them run the same code (``pbf_warp.usd_writer`` and
    ``_StageWriter``).

    Frame k is written at time code k (``sim.frame``). Time codes must be integers that grow by a constant
    stride. The particle set (count, order, materials) must not change during a run. Leaving the ``with``
    block — also by an exception or Ctrl-C — writes every frame already handed to ``write_frame``.
    """

    def __init__(self, path: str | Path, fps: float = 60.0, *, queue_size: int = 4, writer: str | None = None,
                 writers: int | None = None):
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size}")
        writer = DEFAULT_WRITER if writer is None else writer
        if writer not in (WRITER_PROCESS, WRITER_THREAD):
            raise ValueError(f"writer {writer!r}: expected {WRITER_PROCESS!r} or {WRITER_THREAD!r}")
        writers = default_writers(writer) if writers is None else int(writers)
        if writers < 1:
            raise ValueError(f"writers must be at least 1, got {writers}")
        self.path = Path(path)
        if self.path.suffix not in (".usd", ".usda", ".usdc"):
            raise ValueError(f"{self.path}: expected a .usd, .usda or .usdc file")
        self.fps = float(fps)
        self.frames_dir = frames_dir(self.path)
        self.queue_size = int(queue_size)
        self.writer = writer
        self.writers = writers
        self.frames_written = 0  # frames on disk and named by the root layer (as far as the writer has said)
        self.timings = ExportTimings()
        self._queue = None  # usd_writer.FrameQueue
        self._error: BaseException | None = None  # the writer's; it writes nothing after it
        self._error_reported = False
        self._static: _Static | None = None
        self._frames_before = 0  # frames kept from the stage resumed
        self._frames_handed = 0  # frames handed to the writer by write_frame
        self._first_time: int | None = None
        self._last_time: int | None = None
        self._stride: int | None = None
        self._slot_arrays: dict = {}  # (slot, name) -> a Warp CPU array over the slot's view, for wp.copy
        self._pinned = None  # pinned.HostRegistration of the slots, when the frames come from a CUDA device
        self._events: dict = {}  # slot -> the wp.Event recorded after the copies into it
        # from a CUDA device into page-locked slots: device-side copies of the frame's arrays, taken in stream order
        # after its kernels, and the stream that copies them to the slot while the next frame runs (_copy_into)
        self._staging: dict = {}  # name -> a device array like the simulator's
        self._copy_stream = None
        self._pending = None  # (slot, header, event): the last frame, copied asynchronously, not yet handed over

    # -- the caller's side
    def __enter__(self):
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False

    @property
    def is_open(self) -> bool:
        return self._queue is not None

    def open(self):
        """Clear what an earlier export left at this path and start the writer."""
        if self.is_open:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        # the old root goes first, so that no moment leaves a root naming frames of two runs
        self.path.unlink(missing_ok=True)
        for f in self.frames_dir.iterdir():
            if f.name in (STATIC_NAME, MANIFEST_NAME) or f.name.startswith(_TMP_PREFIX) or (
                f.name.startswith("frame.") and f.suffix == ".usdc"
            ):
                f.unlink()
        self._start_writer()
        return self

    def resume(self, sim):
        """Continue the stage already at this path from frame ``sim.frame`` (instead of ``open()``).

        Its frames up to ``sim.frame`` must be on disk; they are kept, later ones are dropped (the root is
        rewritten to end at ``sim.frame`` first, so no moment leaves it naming a missing frame), and
        ``write_frame`` goes on at ``sim.frame + 1``. For a resumed run, whose state at ``sim.frame`` is the one
        that wrote that frame.
        """
        if self.is_open:
            raise RuntimeError("UsdExporter is already open")
        frame = int(sim.frame)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: no stage to resume")
        first = Sdf.Layer.OpenAsAnonymous(str(self.path)).startTimeCode
        first = int(first) if first == int(first) else 0
        if not (self.frames_dir / STATIC_NAME).is_file() or not (self.frames_dir / MANIFEST_NAME).is_file():
            raise ValueError(f"{self.path}: {self.frames_dir} lacks {STATIC_NAME} or {MANIFEST_NAME}")
        missing = [k for k in range(first, frame + 1) if not (self.frames_dir / frame_file_name(k)).is_file()]
        if missing or frame < first:
            raise ValueError(f"{self.path}: cannot resume at frame {frame}: frame {missing[0] if missing else frame} "
                             "is not on disk")
        self._static = self._static_from(sim, sim.particle_count)
        self._first_time, self._last_time, self._stride = first, frame, 1
        # the root is rewritten here, once, by the same code the writer uses
        _StageWriter(self.path, self.fps, self._static, frames_written=frame - first + 1).write_root(frame, first, 1)
        self._frames_before = self.frames_written = frame - first + 1
        for f in self.frames_dir.iterdir():
            if f.name.startswith(_TMP_PREFIX):
                f.unlink()
            elif f.name.startswith("frame.") and f.suffix == ".usdc":
                k = f.name[len("frame."):-len(".usdc")]
                if k.isdigit() and int(k) > frame:
                    f.unlink()
        self._start_writer()
        return self

    def write_frame(self, sim, time_code: int | None = None):
        """Hand the simulator's current state to the writers, at ``time_code`` (default: ``sim.frame``).

        Where ``sim.export_arrays()`` gives them (Simulator's: its Warp arrays of positions, velocities and
        densities, not copies) each array is copied once, by ``wp.copy``, from the device straight into a free slot
        of the shared queue. From a CUDA device the slots are page-locked (pbf_warp.pinned): each array is copied on
        the device, in stream order after the frame's kernels, into a staging array (28 bytes a particle), and from
        there into the slot on a stream of its own, so that the copy over the bus runs beside the next frame's
        kernels instead of between them; the frame goes to the writers at the next call (or flush/close), once an
        event recorded after that copy has completed: the simulation does not wait for it. Otherwise
        ``sim.positions()``, ``sim.velocities()``, ``sim.densities()`` (numpy arrays) are copied into it. On the
        first frame also ``sim.particle_radius``, ``sim.material_ids()``, ``sim.material_names``
        and ``sim.scene``. Waits only when every slot is taken (the writers fell behind).
        """
        self._raise_writer_error()  # the writers stopped after an error (they were closed when it was raised)
        if not self.is_open:
            raise RuntimeError("UsdExporter is not open: use it as a context manager or call open() first")
        self._take_replies()
        self._raise_writer_error()
        t = self._check_time(sim.frame if time_code is None else time_code)
        t0 = time.perf_counter()
        self._submit_pending()  # the last frame's copy, one frame of simulation ago: done by now
        source = getattr(sim, "export_arrays", None)
        arrays = source() if source is not None else None
        if arrays is not None:  # Warp arrays, copied below, once a slot is free
            arrays = dict(arrays)
        else:
            arrays = {"x": sim.positions(), "v": sim.velocities(), "rho": sim.densities()}
        n = len(arrays["x"])
        if self._static is None:
            self._static = self._static_from(sim, n)
        if self._static.body_count:
            arrays["body_pos"], arrays["body_quat"] = sim.body_transforms()
        if n != self._static.particle_count:
            raise ValueError(
                f"particle count changed from {self._static.particle_count} to {n}: "
                "a UsdExporter writes one fixed particle set per stage"
            )
        if not self._queue.is_set_up:
            self._set_up_queue()
            self._pin_slots(arrays)
        t1 = time.perf_counter()
        try:
            slot, views = self._queue.acquire()  # waits only when every slot is taken
        except usd_writer.WriterDied:
            pass  # its reason is among the replies
        self._take_replies()
        self._raise_writer_error()
        t2 = time.perf_counter()
        event = self._copy_into(slot, views, arrays)
        header = (t, self._first_time, self._stride or 1)
        if event is None:
            self._submit(slot, header)
        else:
            self._pending = (slot, header, event)
        self._last_time = t
        self._frames_handed += 1
        t3 = time.perf_counter()
        self.timings.copy += (t1 - t0) + (t3 - t2)
        self.timings.wait += t2 - t1
        self.timings.stall_max = max(self.timings.stall_max, t3 - t0)

    def _submit(self, slot: int, header):
        try:
            self._queue.submit(slot, header)
        except usd_writer.WriterDied:
            self._take_replies()
            self._raise_writer_error()

    def _submit_pending(self):
        """Hand the frame whose copy was left in flight to the writers, once the copy has completed."""
        if self._pending is None:
            return
        import warp as wp

        slot, header, event = self._pending
        self._pending = None
        wp.synchronize_event(event)
        self._submit(slot, header)

    def _pin_slots(self, arrays: dict):
        """Page-lock the shared slots where the frames come from a CUDA device (pbf_warp.pinned)."""
        device = next((a.device for a in arrays.values() if getattr(getattr(a, "device", None), "is_cuda", False)),
                      None)
        if device is not None:
            from .pinned import HostRegistration

            self._pinned = HostRegistration(device, *self._queue.region_span())

    @property
    def pinned(self) -> bool:
        """Whether the frames' device-to-host copies go into page-locked slots, asynchronously."""
        return self._pinned is not None and self._pinned.ok

    def _copy_into(self, slot: int, views: dict, arrays: dict):
        """Copy each array (Warp, on any device, or numpy) into the slot's view of the same name: one copy each.
        Returns the event to wait for before the writers may read the slot (asynchronous copies from a CUDA device
        into page-locked slots), or None when the copies are done."""
        wp = device = None
        staged = []  # (slot array, staging array): copied to the slot on the copy stream
        for name, a in arrays.items():
            if isinstance(a, np.ndarray) or not hasattr(a, "device"):
                np.copyto(views[name], np.asarray(a).reshape(views[name].shape), casting="same_kind")
                continue
            if wp is None:
                import warp as wp  # only where the simulator hands Warp arrays: the writer processes import no Warp
            dst = self._slot_arrays.get((slot, name))
            if dst is None or dst.dtype != a.dtype:
                dst = wp.array(views[name], dtype=a.dtype, device="cpu", copy=False)  # aliases the slot
                if dst.ptr != views[name].ctypes.data or dst.shape != a.shape:
                    raise TypeError(f"{name}: a {a.dtype.__name__} array of shape {a.shape} does not fit its "
                                    f"slot ({views[name].dtype}, {views[name].shape})")
                self._slot_arrays[(slot, name)] = dst
            if a.device.is_cuda and self.pinned:
                device = a.device
                stage = self._staging.get(name)
                if stage is None or stage.shape != a.shape or stage.dtype != a.dtype:
                    # once, between frames (the last frame's copy from it has completed: _submit_pending)
                    stage = self._staging[name] = wp.empty_like(a)
                # on the simulation's stream, after the frame's kernels: device memory, quick. It overwrites what the
                # last frame's copy to its slot read on the copy stream, which nothing on the device orders: that
                # copy is done because write_frame has waited for its event on the host (_submit_pending) first
                wp.copy(stage, a)
                staged.append((dst, stage))
                continue
            wp.copy(dst, a)
            if a.device.is_cuda:
                device = a.device
        if staged:  # asynchronous: an event after the copies tells when the writers may read the slot
            if self._copy_stream is None:
                self._copy_stream = wp.Stream(device)
            self._copy_stream.wait_stream(device.stream)  # after the staging copies
            for dst, stage in staged:
                wp.copy(dst, stage, stream=self._copy_stream)
            event = self._events.get(slot)
            if event is None:
                event = self._events[slot] = wp.Event(device)
            self._copy_stream.record_event(event)
            return event
        if device is not None:
            wp.synchronize_device(device)  # a copy into pageable memory: done before the writer reads it
        return None

    def flush(self):
        """Wait until every frame handed over so far is on disk and named by the root layer (or the writer
        failed: then raise its error)."""
        self._raise_writer_error()
        if not self.is_open:
            return
        self._submit_pending()
        while self.frames_written < self._frames_before + self._frames_handed and self._error is None:
            try:
                self._queue.poll(usd_writer.PARENT_CHECK_S)
            except usd_writer.WriterDied:
                pass
            self._take_replies()
        self._raise_writer_error()

    def close(self):
        """Write every frame handed over so far, stop the writer, and raise any error it met."""
        if not self.is_open:
            return
        if self._error is None:
            self._submit_pending()  # (a writer's error is raised from here, the writers shut first)
        if self.is_open:
            self._shut_queue()
        if not self._error_reported:
            self._raise_writer_error()

    def _shut_queue(self):
        """Close the writers (each writes what it was handed first) and take their last replies."""
        q, self._queue = self._queue, None
        if self._pending is not None:  # not handed over (a writer failed): its copy must still end before the
            import warp as wp  # slots are unlocked and unmapped

            wp.synchronize_event(self._pending[2])
            self._pending = None
        if self._pinned is not None:
            self._pinned.release()
            self._pinned = None
        self._events = {}
        self._staging = {}
        self._copy_stream = None  # (a reopened exporter may take frames from another device)
        try:
            q.close()
        except usd_writer.WriterDied:
            pass
        finally:
            self._take_replies(q)

    def flatten(self, dst: str | Path | None = None) -> Path:
        """After close(): the stage as one self-contained .usdc (default: ``<stem>.flat.usdc`` beside it)."""
        if self.is_open:
            raise RuntimeError("close the exporter before flattening its stage")
        return flatten(self.path, dst)

    _HANDLER = f"{_stage_writer.__module__}:_stage_writer"  # what the writers build (tests put a slower one here)

    def _start_writer(self):
        self._queue = usd_writer.FrameQueue(
            self._HANDLER, (str(self.path), self.fps), slot_count=self.queue_size * self.writers,
            writers=self.writers, mode=self.writer, name=f"usd-writer {self.path.name}",
        )
        self._slot_arrays = {}

    def _set_up_queue(self):
        """Size the shared slots for this particle set, and put the per-particle static arrays beside them."""
        s = self._static
        n, b = s.particle_count, s.body_count
        arrays = {"material_ids": s.material_ids}
        if s.speed_max is not None:
            arrays["speed_max"] = s.speed_max
        if s.body_ids is not None:
            arrays["body_ids"] = s.body_ids
        frame = {"x": (np.float32, (n, 3)), "v": (np.float32, (n, 3)), "rho": (np.float32, (n,))}
        if b:
            frame |= {"body_pos": (np.float32, (b, 3)), "body_quat": (np.float32, (b, 4))}
        frame_bytes = sum(np.dtype(dt).itemsize * int(np.prod(shape)) for dt, shape in frame.values())
        slots = slot_count(self.writers, self.queue_size, frame_bytes, available_memory())
        views = self._queue.set_up({k: (a.dtype, a.shape) for k, a in arrays.items()}, frame,
                                   header=(replace(s, **{k: None for k in arrays}), self._frames_before),
                                   slot_count=slots)
        for k, a in arrays.items():
            views[k][...] = a

    def _take_replies(self, q=None):
        q = q or self._queue
        q.poll(0)
        for msg in q.take_replies():
            if msg[0] == "done":
                _, dt, nbytes, cpu, parts = msg[1]
                for k, sec in parts.items():
                    self.timings.parts[k] = self.timings.parts.get(k, 0.0) + sec
                self.timings.frames += 1
                self.timings.write += dt
                self.timings.write_cpu += cpu
                self.timings.write_max = max(self.timings.write_max, dt)
                self.timings.bytes_written += nbytes
            elif msg[0] == "advanced":  # the root names the first `count` frames handed over, all on disk
                count, dt = msg[1], msg[2]
                self.frames_written = self._frames_before + count
                self.timings.root += dt
            elif self._error is None:  # "error": the first one is the cause
                self._error = msg[1]

    def _check_time(self, time_code) -> int:
        t = float(time_code)
        if t != int(t) or t < 0:
            raise ValueError(f"time code {time_code}: must be a non-negative integer (the frame number)")
        t = int(t)
        if self._last_time is not None:
            stride = t - self._last_time
            if stride <= 0:
                raise ValueError(f"time code {t}: must be greater than the last one written ({self._last_time})")
            if self._stride is None:
                self._stride = stride
            elif stride != self._stride:
                raise ValueError(
                    f"time code {t}: frames must follow each other at a constant stride "
                    f"({self._stride}, from {self._first_time})"
                )
        else:
            self._first_time = t
        return t

    @staticmethod
    def _static_from(sim, count: int) -> _Static:
        names = list(sim.material_names)
        scene = getattr(sim, "scene", None)
        materials = getattr(scene, "materials", {}) or {}
        colors = [tuple(float(c) for c in materials[n].color) if n in materials else (0.2, 0.45, 0.9) for n in names]
        ids = np.ascontiguousarray(sim.material_ids(), dtype=np.int32)
        domain = getattr(scene, "domain", None)
        speed_max = None
        schemes = [getattr(materials.get(n), "color_scheme", None) for n in names]
        if COLOR_VELOCITY in schemes:
            fallback = default_speed_max(scene.simulation.gravity, domain.lower, domain.upper)
            per_material = np.array([
                ((materials[n].speed_max or fallback) if sch == COLOR_VELOCITY else 0.0) for n, sch in zip(names, schemes)
            ], np.float32)
            speed_max = per_material[ids]
        body_ids = body_rest = None
        body_materials = tuple(getattr(sim, "body_materials", ()) or ())
        if body_materials:
            body_ids = np.ascontiguousarray(sim.body_ids(), dtype=np.int32)
            body_rest = np.asarray(sim.body_rest_centers(), np.float32)
        return _Static(
            particle_count=count,
            radius=float(sim.particle_radius),
            material_ids=ids,
            material_names=names,
            material_colors=colors,
            material_opacity=[float(getattr(materials.get(n), "opacity", 1.0)) for n in names],
            domain=(tuple(domain.lower), tuple(domain.upper)) if domain is not None else None,
            colliders=tuple(getattr(scene, "colliders", ()) or ()),
            scene_name=getattr(scene, "name", ""),
            speed_max=speed_max,
            body_ids=body_ids,
            body_materials=body_materials,
            body_rest_centers=body_rest,
        )

    def _raise_writer_error(self):
        if self._error is not None and not self._error_reported and self.is_open:
            # let the other writers finish what they were handed (and the root catch up) before saying how far
            # the stage got: an error of one writer can overtake the sequencer's last 'advanced'
            self._shut_queue()
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise ExportError(
                f"{self.path}: writing the USD stage failed after {self.frames_written} frame(s): {self._error}"
            ) from self._error
        if self._error is not None:
            raise ExportError(f"{self.path}: the USD writer stopped after an error (reported above)")
