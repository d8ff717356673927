"""A bounded queue of frames in shared memory, drained by a writer in another process (or a thread).

The simulation side (``FrameQueue``) owns one shared region: a block of arrays written once (``static``) and
``slot_count`` slots, each holding one frame's arrays. ``acquire()`` hands out a free slot (waiting only when
every slot is still queued or being read), the caller copies a frame into its numpy views, and ``submit()``
sends the slot's number and a small header down a pipe. The writer reads the slot, hands it back with a
``free`` reply as soon as it has taken what it needs, and sends ``done`` once the frame is on disk. So the
simulation thread only copies memory and never waits on the writer's work, unless every slot is full.

``mode="process"``: the writer is a fresh Python (``sys.executable``, started with fork+exec through
``subprocess``, never a bare fork of a process that holds Warp/CUDA state) in its own session, so that a
terminal's Ctrl-C or a SIGTERM to the process group reaches only the simulation process, which then closes the
queue in order. It imports only this module, numpy and the handler's module (not Warp: the ``pbf_warp``
package is mounted bare, without its ``__init__``). It ends when the queue is closed, and also when the
simulation process dies, however it dies (SIGKILL included): its end of the pipe then reads end-of-file after the
last message that was sent whole, and it checks its parent's pid once a second besides. It writes every frame
that was submitted before that and then exits; a frame whose copy the kill interrupted was never submitted.
The shared region is an anonymous memory file (``memfd``) that both processes map, so it is freed when the
last of them exits: a kill leaves nothing behind in /dev/shm. (multiprocessing's "spawn" would start a fresh
Python too, but it imports the caller's ``__main__`` again in the child, which runs a user's script without an
``if __name__ == "__main__"`` guard a second time; this child runs only the writer's code.)

``mode="thread"``: the same writer loop in a thread of this process (for embedded Pythons whose
``sys.executable`` cannot start a child, e.g. inside Blender); it shares the GIL with the simulation.

The handler (``"module:factory"``) is built in the writer as ``factory(config, static_views, header)`` (the
``set_up`` arguments) and must offer
``frame(header, views, release)``, which calls ``release()`` once it no longer reads the views and returns a
small picklable result for the ``done`` reply, and ``close()``.
"""

from __future__ import annotations

import importlib
import json
import mmap
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
from multiprocessing.connection import Connection

import numpy as np

_ALIGN = 64  # bytes: every array starts on a cache line
PARENT_CHECK_S = 1.0  # how often an idle writer process checks that its parent is alive [s]


class WriterDied(RuntimeError):
    """The writer process ended without being asked to (killed, or it crashed)."""


def _layout(specs: dict, offset: int) -> tuple[dict, int]:
    """Byte offsets of named arrays {name: (dtype, shape)} placed from `offset` on; returns them and the end."""
    out = {}
    for name, (dtype, shape) in specs.items():
        offset = -(-offset // _ALIGN) * _ALIGN
        out[name] = (np.dtype(dtype).str, tuple(int(s) for s in shape), offset)
        offset += int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    return out, offset


def _views(buf, placed: dict) -> dict:
    return {name: np.ndarray(shape, dtype=np.dtype(dt), buffer=buf, offset=off) for name, (dt, shape, off) in placed.items()}


def _anonymous_file() -> int:
    """A file descriptor of anonymous memory that a child process can map: memfd on Linux, else an unlinked
    temporary file."""
    if hasattr(os, "memfd_create"):
        return os.memfd_create("pbf-warp-frames", 0)  # not inheritable: passed to the child explicitly
    f = tempfile.TemporaryFile()
    fd = os.dup(f.fileno())
    f.close()
    return fd


class _Region:
    """The shared region as numpy views: 'static' and one dict per slot."""

    def __init__(self, fd: int, size: int, static: dict, slots: list[dict]):
        self.map = mmap.mmap(fd, max(size, 1))
        self.static = _views(self.map, static)
        self.slots = [_views(self.map, s) for s in slots]

    def close(self):
        self.static = self.slots = None
        try:
            self.map.close()
        except BufferError:  # a view is still referenced somewhere: the mapping goes with the last of them
            pass


def _bootstrap_code() -> str:
    # the writer process mounts the pbf_warp package bare (no __init__, so no Warp) and runs serve_child
    # and finds modules where its parent does (its sys.path, as multiprocessing's spawn gives a child)
    return (
        "import json, sys, types\n"
        "sys.path[:] = json.loads(sys.argv[2])\n"
        "pkg = types.ModuleType('pbf_warp'); pkg.__path__ = [sys.argv[1]]; sys.modules['pbf_warp'] = pkg\n"
        "from pbf_warp.usd_writer import serve_child\n"
        "serve_child(sys.argv[3:])\n"
    )


class FrameQueue:
    """The simulation side of the queue.

    handler: ``"module:factory"`` of the writer's handler (imported in the writer); config: picklable, passed to
    it. slot_count: frames that may be queued at once. mode: ``"process"`` or ``"thread"``.
    """

    def __init__(self, handler: str, config, *, slot_count: int, mode: str = "process", name: str = "writer"):
        if mode not in ("process", "thread"):
            raise ValueError(f"writer mode {mode!r}: expected 'process' or 'thread'")
        self.mode = mode
        self.slot_count = int(slot_count)
        self._handler, self._config = handler, config
        self._fd = _anonymous_file()
        self._region: _Region | None = None
        self._free: list[int] = []
        self._replies: list = []  # 'done' results and errors, in order, for the caller to take
        self._closed_reply = False
        self._died: str | None = None
        r1, w1 = os.pipe()  # to the writer
        r2, w2 = os.pipe()  # from the writer
        self._send = Connection(w1, readable=False)
        self._recv = Connection(r2, writable=False)
        self.proc = self.thread = None
        if mode == "process":
            pkg_dir = os.path.dirname(os.path.abspath(__file__))
            try:
                self.proc = subprocess.Popen(
                    [sys.executable, "-c", _bootstrap_code(), pkg_dir, json.dumps(sys.path), str(r1), str(w2),
                     str(self._fd), str(os.getpid()), handler],
                    pass_fds=(r1, w2, self._fd), stdin=subprocess.DEVNULL, start_new_session=True,
                )
            except OSError as e:
                self._send.close()
                self._recv.close()
                os.close(self._fd)
                raise OSError(e.errno, f"cannot start the writer process with {sys.executable!r} ({e.strerror}); "
                              "UsdExporter(..., writer='thread') needs none") from None
            finally:
                os.close(r1)
                os.close(w2)
        else:
            child = (Connection(r1, writable=False), Connection(w2, readable=False))
            self.thread = threading.Thread(target=_serve, args=(*child, self._fd, None, handler),
                                           name=name, daemon=True)
            self.thread.start()

    # -- setup, once the frame's shape is known
    @property
    def is_set_up(self) -> bool:
        return self._region is not None

    def set_up(self, static: dict, frame: dict, header=None) -> dict:
        """Size the region for the static arrays {name: (dtype, shape)} and slot_count frames of the arrays in
        `frame`; returns the static arrays' views (fill them before the first submit)."""
        placed_static, end = _layout(static, 0)
        slots = []
        for _ in range(self.slot_count):
            placed, end = _layout(frame, end)
            slots.append(placed)
        os.ftruncate(self._fd, max(end, 1))
        if hasattr(os, "posix_fallocate"):  # memory short: an error now, not a SIGBUS at the first copy
            os.posix_fallocate(self._fd, 0, max(end, 1))
        self._region = _Region(self._fd, end, placed_static, slots)
        np.frombuffer(self._region.map, np.uint8)[:] = 0  # touch every page once, not during the first frames
        self._layout_msg = ("setup", self._config, end, placed_static, slots, header)
        self._setup_sent = False
        self._free = list(range(self.slot_count))
        return self._region.static

    # -- per frame
    def acquire(self) -> tuple[int, dict]:
        """A free slot and its views; waits while every slot is queued or being read by the writer."""
        if not self._setup_sent:  # the static arrays are filled by now
            self._post(self._layout_msg)
            self._setup_sent = True
        self.poll(0)
        while not self._free:
            if self._died is not None:
                raise WriterDied(self._died)
            self.poll(PARENT_CHECK_S)
        k = self._free.pop()
        return k, self._region.slots[k]

    def submit(self, slot: int, header):
        self._post(("frame", slot, header))

    def poll(self, timeout: float = 0.0):
        """Read the writer's replies that have arrived (waiting up to `timeout` [s] for the first)."""
        if self._recv.closed:
            return
        try:
            while self._recv.poll(timeout):
                timeout = 0
                self._take(self._recv.recv())
        except (EOFError, OSError):
            self._writer_gone()

    def take_replies(self) -> list:
        out, self._replies = self._replies, []
        return out

    def close(self):
        """Ask the writer to finish what it was sent, wait for it, and free everything."""
        try:
            if self._died is None:
                if self._region is not None and not self._setup_sent:
                    self._post(self._layout_msg)
                    self._setup_sent = True
                self._post(("close",))
                while not self._closed_reply and self._died is None:
                    self.poll(PARENT_CHECK_S)
        finally:
            self._send.close()
            self._recv.close()
            if self.proc is not None:
                self.proc.wait()
            if self.thread is not None:
                self.thread.join()
            if self._region is not None:
                self._region.close()
            os.close(self._fd)

    # -- internals
    def _post(self, msg):
        if self._died is not None:
            raise WriterDied(self._died)
        try:
            self._send.send(msg)
        except OSError:  # a broken pipe: the writer is gone
            self._writer_gone()
            raise WriterDied(self._died) from None

    def _take(self, msg):
        kind = msg[0]
        if kind == "free":
            self._free.append(msg[1])
        elif kind in ("done", "error"):
            self._replies.append(msg)
        elif kind == "closed":
            self._closed_reply = True

    def _writer_gone(self):
        if self._died is not None or self._closed_reply:
            return
        if self.proc is not None:
            rc = self.proc.wait()
            how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit status {rc}"
            self._died = f"the writer process ended unexpectedly ({how})"
        else:
            self._died = "the writer thread ended unexpectedly"
        self._replies.append(("error", WriterDied(self._died)))
        self._free = []


# ------------------------------------------------------------------------------------------------ writer side


def serve_child(argv: list[str]):
    """The writer process's main: argv = read fd, write fd, region fd, parent pid, handler."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the simulation process decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    r, w, fd, parent, handler = argv
    _serve(Connection(int(r), writable=False), Connection(int(w), readable=False), int(fd), int(parent), handler)


def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


def _serve(recv: Connection, send: Connection, fd: int, parent: int | None, handler_spec: str):
    """The writer loop: the same for a process and a thread. parent: the pid to watch (None in a thread)."""
    gone = False  # the simulation side has stopped reading: keep writing what was sent, reply nothing

    def reply(msg):
        nonlocal gone
        if not gone:
            try:
                send.send(msg)
            except OSError:
                gone = True

    module, _, factory = handler_spec.partition(":")
    factory = getattr(importlib.import_module(module), factory)
    handler = region = None
    failed = False
    try:
        while True:
            if parent is not None and not recv.poll(PARENT_CHECK_S):
                if os.getppid() != parent:  # orphaned without an end-of-file (should not happen): stop
                    return
                continue
            try:
                msg = recv.recv()
            except (EOFError, OSError):  # the simulation process is gone: everything it sent whole is written
                return
            kind = msg[0]
            if kind == "setup":
                _, config, size, static, slots, header = msg
                region = _Region(fd, size, static, slots)
                try:
                    handler = factory(config, region.static, header)
                except BaseException as e:
                    failed = True
                    reply(("error", _picklable(e)))
            elif kind == "frame":
                _, k, header = msg
                released = False

                def release():
                    nonlocal released
                    if not released:
                        released = True
                        reply(("free", k))

                try:
                    if not failed:
                        reply(("done", handler.frame(header, region.slots[k], release)))
                except BaseException as e:  # nothing is written after an error; the caller raises it
                    failed = True
                    reply(("error", _picklable(e)))
                finally:
                    release()
            elif kind == "close":
                if handler is not None and not failed:
                    try:
                        handler.close()
                    except BaseException as e:
                        reply(("error", _picklable(e)))
                reply(("closed",))
                return
    finally:
        if region is not None:
            region.close()
        recv.close()
        send.close()
