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

**Several writers.** ``writers=N`` starts N of them on the one region (``slot_count`` slots in all); each frame
goes to the writer with the fewest frames outstanding, so frames may finish out of order. Writer 0 is the
sequencer: the others send it each frame they finish (through one pipe that only the writers hold), and it
calls its handler's ``advance`` once the frames before have all finished, in submission order. The sequencer
waits for that pipe's end-of-file, which comes once every other writer has ended, before it ends itself: when
the simulation process is killed, every frame it submitted is written and announced.

``mode="thread"``: the same writer loop in a thread of this process (for embedded Pythons whose
``sys.executable`` cannot start a child, e.g. inside Blender); it shares the GIL with the simulation.

The handler (``"module:factory"``) is built in the writer as ``factory(config, static_views, header)`` (the
``set_up`` arguments) and must offer
``frame(header, views, release)``, which calls ``release()`` once it no longer reads the views and returns a
small picklable result for the ``done`` reply; ``advance(header, count)`` (called in the sequencer only, with the
header of the last of the first `count` frames, once all of them are finished), whose result goes in an
``advanced`` reply; and ``close()``.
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
from multiprocessing.connection import Connection, wait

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


class _Writer:
    """The simulation side's end of one writer: its pipes, its process or thread, what it was handed."""

    def __init__(self, index: int):
        self.index = index
        self.send = self.recv = self.proc = self.thread = None
        self.outstanding = 0  # frames handed to it and not yet on disk
        self.closed = False  # it said 'closed'
        self.died: str | None = None


class FrameQueue:
    """The simulation side of the queue.

    handler: ``"module:factory"`` of the writer's handler (imported in each writer); config: picklable, passed to
    it. slot_count: frames that may be queued at once, over all writers. writers: how many writer processes (or
    threads) write frames at once; each frame goes to the one with the fewest frames outstanding, in turn. Writer 0 is
    also the sequencer: the others tell it (through one pipe of their own, each message a single write of less
    than PIPE_BUF bytes, so never interleaved) which frames they finished, and it calls its handler's
    ``advance(header, count)`` with the header of the last frame of the longest finished run 0..count-1 each time
    that run grows, so frames finished out of order are only ever announced in order. mode: ``"process"`` or
    ``"thread"``.
    """

    def __init__(self, handler: str, config, *, slot_count: int, writers: int = 1, mode: str = "process",
                 name: str = "writer"):
        if mode not in ("process", "thread"):
            raise ValueError(f"writer mode {mode!r}: expected 'process' or 'thread'")
        if writers < 1:
            raise ValueError(f"writers must be at least 1, got {writers}")
        self.mode = mode
        self.slot_count = int(slot_count)
        self._handler, self._config = handler, config
        self._fd = _anonymous_file()
        self._region: _Region | None = None
        self._free: list[int] = []
        self._replies: list = []  # 'done', 'advanced' results and errors, in order of arrival, for the caller
        self._seq = 0  # frames submitted
        self._last = -1  # the writer that took the last frame
        self.writers = [_Writer(i) for i in range(int(writers))]
        # the sequencer's pipe: read by writer 0, written by the others
        seq_r, seq_w = os.pipe() if writers > 1 else (-1, -1)
        try:
            for w in self.writers:
                r1, w1 = os.pipe()  # to the writer
                r2, w2 = os.pipe()  # from the writer
                w.send = Connection(w1, readable=False)
                w.recv = Connection(r2, writable=False)
                seq_fd = seq_r if w.index == 0 else seq_w
                if mode == "thread" and seq_fd >= 0:
                    seq_fd = os.dup(seq_fd)  # each thread closes its own
                own = [r1, w2]  # this process's copies of the writer's ends, closed once it has them
                try:
                    self._start(w, r1, w2, seq_fd, handler, name)
                finally:
                    for fd in own:
                        os.close(fd)
        except BaseException:
            for w in self.writers:
                for c in (w.send, w.recv):
                    if c is not None:
                        c.close()
            os.close(self._fd)
            raise
        finally:
            # only the writers hold the sequencer's pipe: writer 0 reads its end-of-file once the others have ended
            for fd in (seq_r, seq_w):
                if fd >= 0:
                    os.close(fd)

    def _start(self, w: _Writer, r1: int, w2: int, seq_fd: int, handler: str, name: str):
        role = "sequencer" if w.index == 0 else "writer"
        if self.mode == "process":
            pkg_dir = os.path.dirname(os.path.abspath(__file__))
            fds = (r1, w2, self._fd) + ((seq_fd,) if seq_fd >= 0 else ())
            try:
                w.proc = subprocess.Popen(
                    [sys.executable, "-c", _bootstrap_code(), pkg_dir, json.dumps(sys.path), str(r1), str(w2),
                     str(self._fd), str(os.getpid()), handler, role, str(seq_fd)],
                    pass_fds=fds, stdin=subprocess.DEVNULL, start_new_session=True,
                )
            except OSError as e:
                raise OSError(e.errno, f"cannot start the writer process with {sys.executable!r} ({e.strerror}); "
                              "UsdExporter(..., writer='thread') needs none") from None
        else:
            child = (Connection(os.dup(r1), writable=False), Connection(os.dup(w2), readable=False))
            w.thread = threading.Thread(target=_serve, args=(*child, self._fd, None, handler, role, seq_fd),
                                        name=f"{name} {w.index}", daemon=True)
            w.thread.start()

    # -- setup, once the frame's shape is known
    @property
    def is_set_up(self) -> bool:
        return self._region is not None

    def set_up(self, static: dict, frame: dict, header=None, slot_count: int | None = None) -> dict:
        """Size the region for the static arrays {name: (dtype, shape)} and slot_count frames of the arrays in
        `frame` (slot_count: fewer than the queue was made with, e.g. to bound the memory of large frames; at least
        1); returns the static arrays' views (fill them before the first submit)."""
        if slot_count is not None:
            self.slot_count = max(1, min(self.slot_count, int(slot_count)))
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

    def region_span(self) -> tuple[int, int]:
        """The shared region's address and size [bytes] in this process (after set_up)."""
        view = np.frombuffer(self._region.map, np.uint8)
        span = (view.ctypes.data, view.nbytes)
        del view  # no export of the mapping is kept (it could not be closed)
        return span

    @property
    def died(self) -> str | None:
        """Why the first writer that ended unasked ended, or None."""
        return next((w.died for w in self.writers if w.died is not None), None)

    # -- per frame
    def acquire(self) -> tuple[int, dict]:
        """A free slot and its views; waits while every slot is queued or being read by a writer."""
        if not self._setup_sent:  # the static arrays are filled by now
            for w in self.writers:
                self._post(w, self._layout_msg)
            self._setup_sent = True
        self.poll(0)
        while not self._free:
            if self.died is not None:
                raise WriterDied(self.died)
            self.poll(PARENT_CHECK_S)
        k = self._free.pop()
        return k, self._region.slots[k]

    def submit(self, slot: int, header):
        """Hand the frame in `slot` to the writer with the fewest frames outstanding (of those, the next one after
        the writer that took the last frame, in turn)."""
        n = len(self.writers)
        turn = [self.writers[(self._last + 1 + i) % n] for i in range(n)]
        w = min(turn, key=lambda w: w.outstanding)
        self._post(w, ("frame", slot, self._seq, header))
        self._seq += 1
        self._last = w.index
        w.outstanding += 1

    def poll(self, timeout: float = 0.0):
        """Read the writers' replies that have arrived (waiting up to `timeout` [s] for the first)."""
        open_ = {w.recv: w for w in self.writers if not w.recv.closed and w.died is None and not w.closed}
        while open_:
            ready = wait(list(open_), timeout)
            if not ready:
                return
            timeout = 0
            for c in ready:
                w = open_[c]
                try:
                    self._take(w, c.recv())
                except (EOFError, OSError):
                    self._writer_gone(w)
                if w.died is not None or w.closed:
                    del open_[c]

    def take_replies(self) -> list:
        out, self._replies = self._replies, []
        return out

    def close(self):
        """Ask the writers to finish what they were sent, wait for them, and free everything."""
        try:
            for w in self.writers:  # every writer still there, also when another one died
                if w.died is None and not w.closed:
                    try:
                        if self._region is not None and not self._setup_sent:
                            w.send.send(self._layout_msg)
                        w.send.send(("close",))
                    except OSError:
                        self._writer_gone(w)
            self._setup_sent = True
            while any(not w.closed and w.died is None for w in self.writers):
                self.poll(PARENT_CHECK_S)
        finally:
            for w in self.writers:
                w.send.close()
                w.recv.close()
                if w.proc is not None:
                    w.proc.wait()
                if w.thread is not None:
                    w.thread.join()
            if self._region is not None:
                self._region.close()
            os.close(self._fd)

    # -- internals
    def _post(self, w: _Writer, msg):
        if self.died is not None:
            raise WriterDied(self.died)
        try:
            w.send.send(msg)
        except OSError:  # a broken pipe: the writer is gone
            self._writer_gone(w)
            raise WriterDied(self.died) from None

    def _take(self, w: _Writer, msg):
        kind = msg[0]
        if kind == "free":
            self._free.append(msg[1])
        elif kind == "done":
            w.outstanding -= 1
            self._replies.append(msg)
        elif kind in ("advanced", "error"):
            self._replies.append(msg)
        elif kind == "closed":
            w.closed = True

    def _writer_gone(self, w: _Writer):
        if w.died is not None or w.closed:
            return
        if w.proc is not None:
            rc = w.proc.wait()
            how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit status {rc}"
            w.died = f"writer process {w.index} ended unexpectedly ({how})"
        else:
            w.died = f"writer thread {w.index} ended unexpectedly"
        self._replies.append(("error", WriterDied(w.died)))
        self._free = []


# ------------------------------------------------------------------------------------------------ writer side


def serve_child(argv: list[str]):
    """The writer process's main: argv = read fd, write fd, region fd, parent pid, handler, role, sequencer fd."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the simulation process decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    r, w, fd, parent, handler, role, seq_fd = argv
    _serve(Connection(int(r), writable=False), Connection(int(w), readable=False), int(fd), int(parent), handler,
           role, int(seq_fd))


def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


class _Sequencer:
    """Writer 0's record of the finished frames: it announces the longest finished run 0..count-1, in order."""

    def __init__(self):
        self.count = 0  # frames 0..count-1 are finished and announced
        self.finished: dict[int, object] = {}  # seq -> header, finished beyond the run

    def finish(self, seq: int, header):
        self.finished[seq] = header

    def advance(self):
        """The header of the last frame of the run, if it grew, else None."""
        last = None
        while self.count in self.finished:
            last = self.finished.pop(self.count)
            self.count += 1
        return last


def _serve(recv: Connection, send: Connection, fd: int, parent: int | None, handler_spec: str,
           role: str = "sequencer", seq_fd: int = -1):
    """The writer loop: the same for a process and a thread, for writer 0 (role "sequencer", which reads the other
    writers' finished frames from seq_fd and announces them in order) and the others (role "writer", which write
    theirs to it). parent: the pid to watch (None in a thread)."""
    gone = False  # the simulation side has stopped reading: keep writing what was sent, reply nothing

    def reply(msg):
        nonlocal gone
        if not gone:
            try:
                send.send(msg)
            except OSError:
                gone = True

    sequencer = role == "sequencer"
    seq = None  # the sequencer's pipe, from the others (sequencer) or to it (writer)
    if seq_fd >= 0:
        seq = Connection(seq_fd, writable=False) if sequencer else Connection(seq_fd, readable=False)
    order = _Sequencer() if sequencer else None
    handler = region = factory = None
    failed = False  # this writer met an error: it writes no more frames
    announcing = True  # the sequencer goes on naming the frames before a failed one, unless advance() failed

    def finished(k, header):
        """Frame k is on disk: the sequencer announces what is finished in order; a writer tells the sequencer."""
        nonlocal announcing
        if not sequencer:
            try:
                seq.send(("finished", k, header))
            except OSError:  # the sequencer is gone (it failed, or was killed): nobody announces frames now
                pass
            return
        order.finish(k, header)
        last = order.advance()
        if last is not None and announcing and handler is not None:
            try:
                reply(("advanced", order.count, handler.advance(last, order.count)))
            except BaseException as e:
                announcing = False
                reply(("error", _picklable(e)))

    main_open = True  # the simulation side may send more
    others_open = sequencer and seq is not None  # writers that may still report finished frames
    closing = False
    try:
        try:
            module, _, name = handler_spec.partition(":")
            factory = getattr(importlib.import_module(module), name)
        except BaseException as e:  # reported at the first frame; the loop goes on so that close() is answered
            failed = True
            reply(("error", _picklable(e)))
        while main_open or others_open:
            conns = ([recv] if main_open else []) + ([seq] if others_open else [])
            ready = wait(conns, PARENT_CHECK_S if parent is not None else None)
            if not ready:
                if parent is not None and os.getppid() != parent:  # orphaned without an end-of-file: stop
                    return
                continue
            if others_open and seq in ready:
                try:
                    _, k, header = seq.recv()
                except (EOFError, OSError):  # every other writer has ended
                    others_open = False
                else:
                    finished(k, header)
            if not main_open or recv not in ready:
                continue
            try:
                msg = recv.recv()
            except (EOFError, OSError):  # the simulation process is gone: everything it sent whole is written
                main_open = False
                gone = True
                continue
            kind = msg[0]
            if kind == "setup":
                _, config, size, static, slots, header = msg
                region = _Region(fd, size, static, slots)
                try:
                    if not failed:
                        handler = factory(config, region.static, header)
                except BaseException as e:
                    failed = True
                    reply(("error", _picklable(e)))
            elif kind == "frame":
                _, slot, k, header = msg
                released = False

                def release():
                    nonlocal released
                    if not released:
                        released = True
                        reply(("free", slot))

                ok = False  # on disk: only then is it reported finished
                try:
                    if not failed:
                        reply(("done", handler.frame(header, region.slots[slot], release)))
                        ok = True
                except BaseException as e:  # nothing is written after an error; the caller raises it
                    failed = True
                    reply(("error", _picklable(e)))
                finally:
                    release()
                if ok:
                    finished(k, header)
            elif kind == "close":
                main_open = False
                closing = True
                if not sequencer and seq is not None:
                    seq.close()  # this writer has reported all it will: the sequencer may see its end
                    seq = None
        if closing:
            if handler is not None and not failed:
                try:
                    handler.close()
                except BaseException as e:
                    reply(("error", _picklable(e)))
            reply(("closed",))
    finally:
        if region is not None:
            region.close()
        recv.close()
        send.close()
        if seq is not None:
            seq.close()
