"""Run under mpiexec by tests/test_distributed.py: distributed runs whose results rank 0 saves for the test.

    mpiexec -n P python tests/mpi_worker.py OUT_DIR

writes OUT_DIR/dist_<P>.npz: the wide tank after EXACT_FRAMES frames (default schedule, and with no refresh of
the ghosts inside a substep), oil and water after EXACT_FRAMES frames, and the dam break's statistics and
particle-id checks frame by frame.
"""

import sys
from pathlib import Path

import numpy as np

from helpers import DAM_BREAK_FRAMES, EXACT_FRAMES, dam_break_small, dam_break_stats, oil_water_small, wide_tank
from pbf_warp.distributed import DistributedSimulator


def main(out: Path):
    res = {}
    for name, refresh in (("exact", True), ("norefresh", False)):
        sim = DistributedSimulator(wide_tank(), "cpu", capacity_factor=1.0)  # no spare slots: the arrays grow
        if not refresh:
            sim.schedule = [False] * len(sim.schedule)
        for _ in range(EXACT_FRAMES):
            sim.step()
        g = sim.gather()
        if sim.rank == 0:
            res[f"{name}_x"], res[f"{name}_id"] = g["x"], g["id"]
        res[f"{name}_ghosts"] = np.array(sim.comm.gather(sim.ghosts, root=0) or [])
        res[f"{name}_grown"] = sim.comm.allreduce(sim.grown)
        sim.close()
    sim = DistributedSimulator(oil_water_small(), "cpu")
    for _ in range(EXACT_FRAMES):
        sim.step()
    g = sim.gather()
    if sim.rank == 0:
        res["oil_x"], res["oil_id"] = g["x"], g["id"]
    sim.close()
    scene = dam_break_small()
    sim = DistributedSimulator(scene, "cpu")
    stats, ids_ok, owned = [], [], []
    for _ in range(DAM_BREAK_FRAMES):
        sim.step()
        g = sim.gather()
        owned.append(sim.owned_counts())
        if sim.rank == 0:
            ids_ok.append(bool(len(g["id"]) == sim.particle_count and np.array_equal(g["id"], np.arange(sim.particle_count))))
            stats.append(dam_break_stats(g["x"], g["rho"], scene))
    migrations = sim.comm.allreduce(sim.migrations)
    if sim.rank == 0:
        res.update(stats=np.array(stats), ids_ok=np.array(ids_ok), owned=np.array(owned), migrations=migrations,
                   rebalances=sim.rebalances, count=sim.particle_count)
        np.savez(out / f"dist_{sim.size}.npz", **res)
    sim.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
