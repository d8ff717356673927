"""How fast the folder that `pbf-warp bench --overhead` exports into (tempfile's default) takes files, without USD:
1, 2, 4 and 8 processes each writing 8 files of 32 MB (a frame of 1M particles) with numpy tofile and renaming
them into place, no fsync, as the exporter's writers do. Compare its frames a second with the writers' (`pbf-warp
bench --export --writers N`) to see whether the disk or the writers set export's pace.

    python benchmarks/write_rate.py
"""

import os
import tempfile
import time
from multiprocessing import Process

import numpy as np

FRAME_MB = 32  # 1M particles x 32 B (points, velocities, density, speed)
FILES = 8  # per process


def _write(folder: str, k: int):
    a = np.random.default_rng(k).random(FRAME_MB * 2**20 // 4, dtype=np.float32)
    for f in range(FILES):
        path = os.path.join(folder, f"w{k}.{f}.bin")
        a.tofile(path + ".tmp")
        os.replace(path + ".tmp", path)


def main():
    with tempfile.TemporaryDirectory(prefix="pbf-warp-write-rate-") as tmp:
        print("folder", tmp, flush=True)
        for procs in (1, 2, 4, 8):
            ps = [Process(target=_write, args=(tmp, k)) for k in range(procs)]
            t0 = time.perf_counter()
            for p in ps:
                p.start()
            for p in ps:
                p.join()
            dt = time.perf_counter() - t0
            gb = procs * FILES * FRAME_MB / 1024
            print(f"{procs} process(es): {gb:.2f} GB in {dt:.2f} s = {gb / dt:.2f} GB/s = "
                  f"{procs * FILES / dt:.1f} frames of {FRAME_MB} MB a second", flush=True)
            for name in os.listdir(tmp):
                os.remove(os.path.join(tmp, name))


if __name__ == "__main__":
    main()
