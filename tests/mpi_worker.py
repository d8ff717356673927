"""Run under mpiexec by tests/test_distributed.py: distributed runs whose results rank 0 saves for the test.

    mpiexec -n P python tests/mpi_worker.py OUT.npz DEVICE [PART ...]

runs on DEVICE ("cpu", or "cuda": rank k on cuda:k % GPUs) and writes OUT.npz with the PARTs (default all):
"bodies", the floating balls after BODY_FRAMES frames (and with goal positions given to the owned body particles
only, not to the ghosts); "idle", the narrow column after BODY_FRAMES frames; "exact", the wide tank after
EXACT_FRAMES frames (default schedule, and with no refresh of the ghosts inside a substep); "oil", oil and water
after EXACT_FRAMES frames; "dam", the dam break's statistics and particle-id checks frame by frame. Always: each
rank's device, how its exchanges reached MPI (pbf_warp.mpi_transfer: PBF_WARP_MPI_CUDA) and what the MPI library
said about CUDA support.
"""

import sys
from pathlib import Path

import numpy as np

from helpers import (BODY_FRAMES, DAM_BREAK_FRAMES, EXACT_FRAMES, dam_break_small, dam_break_stats, floating_balls,
                     narrow_column, oil_water_small, wide_tank)
from pbf_warp.distributed import DistributedSimulator
from pbf_warp.mpi_transfer import mpi_cuda_support

DEVICE = "cpu"


def bodies(res: dict):
    """The floating balls: which ranks own each body's particles at the start, then after BODY_FRAMES frames the
    particles, the body transforms and the owned counts of every frame."""
    for name, ghost_goals in (("body", True), ("body_noghost", False)):
        sim = DistributedSimulator(floating_balls(), DEVICE, capacity_factor=1.0)  # no spare slots: the arrays grow
        if not ghost_goals:  # the control: the ghosts of a body keep the x* the solver gave them
            hold = sim.bodies.hold

            def owned_only(*args, sim=sim, hold=hold):
                hold(*args)
                sim.bodies.held = sim.bodies.owned  # the held list starts with the owned ones

            sim.bodies.hold = owned_only
        g = sim.gather()
        ids, owned = sim.body_ids(), []
        if sim.rank == 0:
            owner = sim.slabs.owner(g["x"][:, sim.axis])
            res[f"{name}_owners"] = np.array([len(np.unique(owner[ids == b])) for b in range(sim.body_count)])
            res[f"{name}_x0"] = g["x"]
        for _ in range(BODY_FRAMES):
            sim.step()
            owned.append(sim.owned_counts())
        g = sim.gather()
        centre, quat = sim.body_transforms()
        if sim.rank == 0:
            res.update({f"{name}_x": g["x"], f"{name}_id": g["id"], f"{name}_ids": ids, f"{name}_centre": centre,
                        f"{name}_quat": quat, f"{name}_owned": np.array(owned),
                        f"{name}_rest_centre": sim.body_rest_centers()})
        res[f"{name}_grown"] = sim.comm.allreduce(sim.grown)
        sim.close()


def idle_rank(res: dict):
    """The narrow column over BODY_FRAMES frames (a rank without particles joins every exchange)."""
    sim = DistributedSimulator(narrow_column(), DEVICE)
    res["idle_owned"] = np.array(sim.comm.gather(sim.owned, root=0) or [])
    for _ in range(BODY_FRAMES):
        sim.step()
    g = sim.gather()
    if sim.rank == 0:
        res["idle_x"], res["idle_centre"] = g["x"], sim.body_transforms()[0]
    sim.close()


def exact(res: dict):
    """The wide tank over EXACT_FRAMES frames, with and without the refreshes of the ghosts' x*."""
    for name, refresh in (("exact", True), ("norefresh", False)):
        sim = DistributedSimulator(wide_tank(), DEVICE, capacity_factor=1.0)  # no spare slots: the arrays grow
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


def oil(res: dict):
    """Oil and water over EXACT_FRAMES frames."""
    sim = DistributedSimulator(oil_water_small(), DEVICE)
    for _ in range(EXACT_FRAMES):
        sim.step()
    g = sim.gather()
    if sim.rank == 0:
        res["oil_x"], res["oil_id"] = g["x"], g["id"]
    sim.close()


def dam(res: dict):
    """The dam break over DAM_BREAK_FRAMES frames: statistics, ids and owned counts frame by frame."""
    scene = dam_break_small()
    sim = DistributedSimulator(scene, DEVICE)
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
    sim.close()


PARTS = {"bodies": bodies, "idle": idle_rank, "exact": exact, "oil": oil, "dam": dam}


def main(out: Path, parts: list[str]):
    from mpi4py import MPI

    res = {}
    for part in parts:
        PARTS[part](res)
    sim = DistributedSimulator(narrow_column(), DEVICE)  # (the transfer is chosen before any particle moves)
    comm = sim.comm
    res["devices"] = np.array(comm.allgather(str(sim.device)))
    res["transfers"] = np.array(comm.allgather(sim.transfer.name))
    support = mpi_cuda_support()
    res["mpi_cuda_support"] = -1 if support is None else int(support)
    res["mpi_library"] = MPI.Get_library_version()
    sim.close()
    if comm.Get_rank() == 0:
        np.savez(out, **res)


if __name__ == "__main__":
    DEVICE = sys.argv[2]
    main(Path(sys.argv[1]), sys.argv[3:] or list(PARTS))
