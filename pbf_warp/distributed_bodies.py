"""Rigid bodies in a distributed run (pbf_warp.distributed): shape matching of bodies whose particles are spread
over several ranks.

Shape matching (pbf_warp.kernels.rigid, Müller et al. 2005) sums over all the particles of a body, and a body
near a slab border has particles owned by several ranks (and ghost copies on others). So every rank keeps a copy
of all the bodies' particles, in the order of the whole scene's body particles (body b's are
``bodies.start[b] ..`` of :class:`~pbf_warp.kernels.rigid.Bodies`):

* at the start of a substep, each rank sends the positions x of the body particles it owns, with their ids, to
  every rank (one ``Allgatherv``): the copy's start-of-substep positions, which tell the matching the side a
  particle came from, and where each body particle's entry arrives;
* after every delta p pass (the solver's ``hooks.match_bodies``, in place of its own shape matching), each rank
  sends the predicted positions x* of the body particles it owns (one ``Allgatherv`` of 12 bytes a body
  particle). Every rank then runs the single-rank kernel ``rigid.match_bodies`` on the copy: the same inputs in
  the same order, so every rank finds the same centre of mass and rotation of every body, bitwise those a
  single-rank run finds from the same x*;
* and moves its body particles, owned and ghosts, to their goal positions (``apply_goal_positions_listed``):
  the ghosts stay what their owners hold, so the halo stays exact.

A body particle's body and rest offset depend only on its id, so every rank keeps the whole scene's table (a
few floats per body particle) and nothing but x and x* travels. Rigid-rigid contacts and the multiphase solve act
per particle and need nothing more. Cost per match: 12 bytes per body particle of the scene to every rank, and
the matching (one thread per body) repeated on every rank; for scenes with few body particles next to the fluid,
as the bundled ones (a few hundred), that is small against the halo. A scene with a great many body particles
would rather reduce per-body sums (sum x, sum x q^T: 16 floats a body); not done.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import distributed as dk
from .kernels import rigid


class BodyExchange:
    """The bodies' copy of one rank of ``sim`` (a DistributedSimulator whose model has bodies).

    model.bodies describes the copy: body b's particles are entries start[b] .. start[b] + count[b] - 1, their
    rest offsets [m] rest[..]; the whole scene's body particles are the ids first_id .. first_id + count - 1
    (particle ids, after the fluid's).
    """

    def __init__(self, sim, first_id: int, body_of: np.ndarray):
        self.sim = sim
        self.first_id = int(first_id)
        self.body_of = np.asarray(body_of, np.int32)  # body of each body particle, shape [body particles]
        self.count = n = len(self.body_of)
        d = sim.device
        self.arrival = wp.zeros(n, dtype=int, device=d)  # body particle j -> its entry in the copy's arrays
        self.x_start = wp.zeros(n, dtype=wp.vec3, device=d)  # x at the start of the substep [m], arrival order
        self.x_pred = wp.zeros(n, dtype=wp.vec3, device=d)  # x* after the latest delta p pass [m], arrival order
        self.send_index = wp.zeros(n, dtype=int, device=d)  # local index of each owned body particle
        self.send_x = wp.zeros(n, dtype=wp.vec3, device=d)  # their x* [m], packed
        self.host_send = sim.transfer.host_buffer(n)  # staging buffers (pbf_warp.mpi_transfer), None if direct
        self.host_recv = sim.transfer.host_buffer(n)
        self.local_index = wp.zeros(n, dtype=int, device=d)  # local index of each body particle held, owned or ghost
        self.local_member = wp.zeros(n, dtype=int, device=d)  # and its body particle index j
        self.held = 0  # body particles held (owned and ghosts)
        self.owned = 0  # of which owned
        self.counts = np.zeros(sim.size, np.int32)  # body particles owned by each rank

    def particle_body(self, gid: np.ndarray) -> np.ndarray:
        """The body of each particle id, -1 for fluid."""
        j = gid - self.first_id
        return np.where(j >= 0, self.body_of[np.maximum(j, 0)], -1).astype(np.int32)

    def hold(self, gid: np.ndarray, owned: int, x: np.ndarray):
        """The rank's particles are now these ids (the first `owned` its own) at positions x [m], shape [len(gid), 3];
        their body particles are listed, and the owned ones' start-of-substep positions go to every rank
        (collective)."""
        sim, MPI = self.sim, self.sim.MPI
        held = np.nonzero(gid >= self.first_id)[0].astype(np.int32)
        mine = held[held < owned]
        self.held, self.owned = len(held), len(mine)
        sim._put(self.local_index, held)
        sim._put(self.local_member, gid[held] - self.first_id)
        sim._put(self.send_index, mine)
        x = x[mine]
        rec = np.empty((len(mine), 4), np.int32)
        rec[:, 0:3] = np.ascontiguousarray(x, np.float32).view(np.int32)
        rec[:, 3] = gid[mine]
        sim.comm.Allgather(np.array([len(mine)], np.int32), self.counts)
        if self.counts.sum() != self.count:
            raise RuntimeError(f"distributed run: {self.counts.sum()} body particles owned, the scene has {self.count}")
        recv = np.empty((self.count, 4), np.int32)
        sim.comm.Allgatherv(rec, [recv, (self.counts * 4, self._displs() * 4), MPI.INT32_T])
        arrival = np.empty(self.count, np.int32)
        arrival[recv[:, 3] - self.first_id] = np.arange(self.count, dtype=np.int32)
        sim._put(self.arrival, arrival)
        sim._put(self.x_start, np.ascontiguousarray(recv[:, 0:3]).view(np.float32))

    def _displs(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int32)

    def match(self, solver):
        """Shape matching after a delta p pass (SolverPBF.hooks.match_bodies): the owned body particles' x* to
        every rank, every body matched on the copy (solver.body_x, body_r), goal positions for the particles held."""
        sim, MPI, d, t = self.sim, self.sim.MPI, self.sim.device, self.sim.transfer
        m = solver.model
        if self.owned:
            wp.launch(dk.gather_vec3, self.owned, [solver.x_pred, self.send_index, solver.slot_of], [self.send_x],
                      device=d)
        sim.comm.Allgatherv([t.outgoing(self.send_x, self.host_send, self.owned), MPI.FLOAT],
                            [t.incoming(self.x_pred, self.host_recv), (self.counts * 3, self._displs() * 3), MPI.FLOAT])
        t.arrived(self.x_pred, self.host_recv, self.count)
        solver.launch(rigid.match_bodies, m.body_count,
                      [m.bodies, self.arrival, self.x_pred, self.x_start, m.boundary, m.particle_radius],
                      [solver.body_x, solver.body_r])
        if self.held:
            solver.launch(dk.apply_goal_positions_listed, self.held,
                          [self.local_index, self.local_member, m.particle_body, solver.slot_of, m.bodies.rest,
                           solver.body_x, solver.body_r], [solver.x_pred])
