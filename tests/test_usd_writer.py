"""The writer process: the simulation side goes on copying frames while the writer holds its own GIL, and the
writer neither outlives a killed parent nor loses what was handed to it.

The handler below runs inside the writer (process or thread); pbf_warp.usd_writer imports it by name, so this
module must stay importable without pxr or Warp (the writer mounts the pbf_warp package bare).
"""

import ctypes
import os
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

from pbf_warp import usd_writer

N = 1000
HOLD_S = 4  # the longest the handler holds the GIL waiting for the simulation side [s]


class HoldTheGil:
    """A handler whose first frame blocks in one C call that keeps the GIL (as OpenUSD does while it writes a
    layer): system() of a shell that marks that it has started and then waits, up to HOLD_S, for a byte from the
    simulation side through a FIFO. The frame's result says whether that byte came while the GIL was held."""

    def __init__(self, config, static, header):
        self.fifo, self.holding, self.got = config
        self.libc = ctypes.PyDLL(None)  # PyDLL: the GIL is *not* released during its calls

    def frame(self, header, views, release):
        x0 = float(views["x"][0, 0])
        release()
        got_through = None
        if header == 0:
            f, h, g = (shlex.quote(p) for p in (self.fifo, self.holding, self.got))
            self.libc.system(f"touch {h} && timeout {HOLD_S} head -c 1 {f} > {g}".encode())
            got_through = os.path.getsize(self.got) == 1
        return header, x0, got_through, "warp" in sys.modules

    def advance(self, header, count):
        return header, count

    def close(self):
        pass


def make_handler(config, static, header):
    return HoldTheGil(config, static, header)


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_the_simulation_side_keeps_copying_while_the_writer_holds_the_gil(mode, tmp_path, monkeypatch):
    # the writer process imports this module by name
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    fifo, holding, got = tmp_path / "fifo", tmp_path / "holding", tmp_path / "got"
    os.mkfifo(fifo)
    fd = os.open(fifo, os.O_RDWR)  # keeps the FIFO open: a byte written waits there until read
    q = usd_writer.FrameQueue(f"{__name__}:make_handler", (str(fifo), str(holding), str(got)), slot_count=4,
                              mode=mode)
    handed = []
    try:
        q.set_up({}, {"x": (np.float32, (N, 3))})
        for k in range(4):
            slot, views = q.acquire()  # four slots: none of these waits for the writer
            views["x"][...] = k
            q.submit(slot, k)
            handed.append(k)
            if k == 0:
                while not holding.exists():  # from here the writer is inside its GIL-holding call, on frame 0
                    q.poll(0.01)
        os.write(fd, b"x")  # frames 1-3 are copied and handed over: let the writer go on
    finally:
        q.close()
        os.close(fd)
    done = [msg[1] for msg in q.take_replies() if msg[0] == "done"]
    assert [d[:2] for d in done] == [(k, float(k)) for k in range(4)]  # every frame, in order, as copied
    assert handed == [0, 1, 2, 3]
    # a process writer holds its own GIL: this process got through while it was held. A thread shares this
    # process's GIL: nothing here ran until the writer let go (the stall the process writer removes)
    assert done[0][2] is (mode == "process")
    if mode == "process":
        assert not done[0][3]  # the writer process did not import Warp (no CUDA context of its own on a GPU machine)
