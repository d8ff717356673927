"""One scene over several processes (MPI ranks), each on its own device: slab domain decomposition with ghosts.

Run under MPI (``mpirun -n 4 pbf-warp run SCENE --distributed``); mpi4py is imported only here.

**Decomposition.** The domain is cut along its longest axis into one slab per rank, rank r owning the particles
whose coordinate on that axis lies in [bounds[r-1], bounds[r]) (the first and the last slab are open). The cuts
are placed so that every rank owns about as many particles (a histogram of the coordinates, summed over the
ranks), at the start and again whenever the most loaded rank holds more than (1 + rebalance_tolerance) times
the mean; particles then migrate to their new owner.

**Ghosts and the exchanges.** At the start of every substep each rank sends (i) the particles that left its slab
to their new owner (migration: a particle has exactly one owner at any time, so none is lost or duplicated) and
then (ii) a copy of every particle within a halo of width ``halo_layers`` h + 2 e of another rank's slab (its
position, velocity and warm-start lambda sum; e is the largest predictor displacement |v + g dt| dt of the
substep, over all ranks). The rank then runs the unchanged :class:`~pbf_warp.solver.SolverPBF` on its own
particles plus these ghosts.

A pass of the solver that reads its neighbours (within h) gives the right value to a particle only if every
neighbour is present with the right inputs, so each such pass spoils one more layer h of the halo, from its outer
edge inwards. A substep of the solver has 2 iterations + 3 such passes (the warm start's delta p, lambda and
delta p of every iteration, then vorticity, and vorticity confinement with XSPH; the warm-start lambda is the
particle's own lam_acc, averaged over its neighbours at the end of the last substep), so two schemes are exact:

* a halo as deep as the whole substep (2 iterations + 3 layers) with one exchange per substep (redundant
  computation in the halo);
* a shallower halo, with the ghosts' predicted positions x* refreshed from their owners between passes (the
  solver's ``hooks.after_delta``, after each delta p pass). PBF's Jacobi iterations need the neighbours'
  lambda; here the ghosts recompute their own lambda from refreshed positions, which is exact one layer deep,
  so only x* travels (12 bytes a ghost) and never lambda.

Every depth in between works too: :func:`exchange_schedule` (pbf_warp.decomposition) tracks how deep each
quantity of the substep is exact (``halo_depths``, the pass structure of SolverPBF.step) and refreshes x*
at the fewest delta p passes that keep every pass exact for the owned particles. The default depth is chosen by
measurement (README, "Running on several processes"). The result is the single-rank one up to the summation
order of the neighbour sums (float rounding), which tests/test_distributed.py checks.

**Devices and buffers.** Each rank runs on ``cuda:<local rank % GPUs>`` (ranks on one node share its GPUs in
turn, several on one GPU if there are more ranks than GPUs) or on the CPU, with the CPU's cores shared out between
the node's ranks. The exchanges between passes are packed on the device (pbf_warp.kernels.distributed) and go
to MPI through host buffers, or straight from the device arrays with a CUDA-aware MPI (pbf_warp.mpi_transfer:
PBF_WARP_MPI_CUDA=auto|staged|direct); the start-of-substep exchange and the gathers select their particles on
the host. Every host copy of a device array goes through ``_host`` and ``_put``.

**Output.** Rank 0 gathers the particles, ordered by particle id, once per frame and writes the same stage as a
single-rank run (pbf_warp.usd_export.UsdExporter): one /World/Fluid prim with every particle, in id order.

**Rigid bodies.** Shape matching sums over a whole body, whose particles may be owned by several ranks: every
rank keeps a copy of all the bodies' particles, refreshed after every delta p pass, and matches every body on
it with the single-rank kernel (pbf_warp.distributed_bodies, through the solver's ``hooks.match_bodies``).

**Checkpoints.** Rank 0 saves the particles it gathered (pbf_warp.checkpoint, in id order: a single-rank run's
checkpoint); a resumed run gives every rank the whole checkpoint, and each takes its particles (``_restore``).

Not supported in a distributed run: the preview renderer, and CUDA graphs (the exchanges synchronise with the
host between passes).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import warp as wp

from .decomposition import Slabs, balanced_bounds, exchange_schedule
from .distributed_bodies import BodyExchange
from .kernels import distributed as dk
from .kernels import guards
from .model import Model, needs_several_materials
from .mpi_transfer import DistributedError, Transfer, choose_direct, mpi_cuda_setting
from .scene import Scene, load_scene
from .simulator import Simulator, resolve_device
from .solver import SolverPBF

# default halo depth in h, chosen by measurement (README): 3 refreshes of x* a substep with 4 iterations; 3 h is the
# shallowest exact depth (x* refreshed after every delta p pass)
HALO_LAYERS = 4
REBALANCE_TOLERANCE = 0.10  # rebalance when the most loaded rank owns more than 1.1 x the mean
HISTOGRAM_BINS = 8192  # bins of the particle-count histogram that places the cuts
_RECORD = 8  # a particle on the wire: x (3), v (3), lambda sum (1) as float32 bits, and its id: 8 int32 words


def import_mpi():
    """mpi4py's MPI module, or DistributedError saying how to get it."""
    try:
        from mpi4py import MPI
    except ImportError as e:
        raise DistributedError(f"--distributed needs mpi4py and an MPI library ({e}); install them with "
                               "pip install 'pbf-warp[mpi]' and start the run with mpirun / mpiexec / srun") from None
    return MPI


# -- the rank's Model: capacity slots, filled by the simulator


class _RankModel(Model):
    """The scene's Model with ``capacity`` particle slots instead of the scene's particles.

    capacity: an int, or a callable given the whole scene's initial positions [m], shape [N, 3], that returns
    it (then ``global_particles`` keeps the scene's positions, velocities and material ids, fluid first, then
    the bodies' particles as in Model). The slots' contents (particle_body included) are written by
    DistributedSimulator; ``multiphase`` is the whole scene's. The rigid bodies are the whole scene's, but
    ``bodies`` (and body_start, body_particle_count) index the bodies' copy of pbf_warp.distributed_bodies, the
    scene's body particles in order from 0, not the slots; ``global_fluid_count`` is the scene's fluid particles
    (the first body particle's id) and ``global_body_of`` the body of each body particle.
    """

    def __init__(self, scene: Scene, device, capacity, multiphase: bool | None = None):
        self._capacity = capacity
        self._multiphase = multiphase
        self.global_particles = None
        super().__init__(scene, device)  # its memory check already counts the whole scene's several materials
        xb, _, mb, rest, start, count = self._scene_bodies
        self.body_count = len(start)
        self.global_body_of = np.repeat(np.arange(self.body_count, dtype=np.int32), count)
        if self.body_count:
            d = self.device
            self.body_start = self.bodies.start = wp.array(np.asarray(start, np.int32), dtype=int, device=d)
            self.body_particle_count = self.bodies.count = wp.array(np.asarray(count, np.int32), dtype=int, device=d)
            self.bodies.rest = wp.array(rest, dtype=wp.vec3, device=d)
            self.body_material = [self.material_names[mb[s0]] for s0 in start]
            self._rest_centers = np.array([xb[a:a + k].astype(np.float64).mean(0) for a, k in zip(start, count)],
                                          np.float32)
        # (particles.multiphase is Model's, from _several_materials below)
        self.particles.corrected = 1 if self.body_count else 0  # as Model: the scene's bodies are the rank's

    def body_rest_centers(self) -> np.ndarray:
        return self._rest_centers if self.body_count else np.zeros((0, 3), np.float32)

    def particle_mass_of_material(self) -> np.ndarray:
        """A particle's mass [kg] for each material, as Model computes it: rho0 V."""
        density = self.material_density.numpy()
        return (density * self.lattice.volume).astype(np.float32)

    def _initial_particles(self, scene: Scene):
        self._scene_bodies = super()._initial_bodies(scene)
        if callable(self._capacity):
            fluid, bodies = super()._initial_particles(scene), self._scene_bodies
            self.global_fluid_count = len(fluid[0])
            self.global_particles = tuple(np.concatenate([a, b]) for a, b in zip(fluid, bodies[:3]))
            self._capacity = int(self._capacity(self.global_particles[0]))
        c = self._capacity
        return np.zeros((c, 3), np.float32), np.zeros((c, 3), np.float32), np.zeros(c, np.int32)

    def _several_materials(self, material: np.ndarray, body_count: int) -> bool:
        """The whole scene's (the slots' placeholder materials are all 0 and hold no body of their own): as given
        (a grown rank keeps its first decision), else from the scene's particles and bodies."""
        if self._multiphase is not None:
            return self._multiphase
        return needs_several_materials(self.global_particles[2], len(self._scene_bodies[4]))

    def _initial_bodies(self, scene: Scene):
        """None of the slots' own: the bodies' particles are in the slots too."""
        return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.int32),
                np.zeros((0, 3), np.float32), [], [])


def _float_bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.int32)


class DistributedSimulator(Simulator):
    """A scene simulated with PBF by every rank of ``comm`` (default MPI.COMM_WORLD), each on its own device.

    Every rank constructs one and calls the same methods in the same order (``step``, ``gather``, ``run`` are
    collective). device: "cpu" (default), or "cuda" for cuda:<local rank % GPUs>. mpi_cuda: "auto", "staged" or
    "direct", how the exchanges reach MPI (pbf_warp.mpi_transfer; default: PBF_WARP_MPI_CUDA, else auto).
    halo_layers: the halo depth in h (default HALO_LAYERS; at least 3; from 2 iterations + 3 on, the ghosts are
    not refreshed inside a substep, see :func:`exchange_schedule`). rebalance_tolerance: the load imbalance [-]
    beyond which the cuts are moved. capacity_factor: particle slots allocated per
    particle the rank holds (grown by the same factor when exceeded).

    The Simulator's properties and CFL substeps hold for the whole scene (the largest speed is taken over all
    ranks). ``positions()``, ``velocities()``, ``densities()`` return the arrays of the last ``gather()``, in
    particle id order, on rank 0 (None on the others).
    """

    def __init__(self, scene: Scene | str | Path, device="cpu", *, comm=None, halo_layers: int = HALO_LAYERS,
                 rebalance_tolerance: float = REBALANCE_TOLERANCE, capacity_factor: float = 1.5,
                 mpi_cuda: str | None = None):
        MPI = import_mpi()
        setting = mpi_cuda_setting(mpi_cuda)
        self.MPI = MPI
        self.comm = comm if comm is not None else MPI.COMM_WORLD
        self.rank, self.size = self.comm.Get_rank(), self.comm.Get_size()
        node = self.comm.Split_type(MPI.COMM_TYPE_SHARED, key=self.rank)
        self.local_rank, self.local_size = node.Get_rank(), node.Get_size()
        node.Free()
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        self.scene = scene
        name = str(device or "cpu")
        if name == "cuda":
            resolve_device("cuda")  # DeviceError without CUDA
            name = f"cuda:{self.local_rank % wp.get_cuda_device_count()}"
        self.device = resolve_device(name)
        self.transfer = Transfer(self.device, choose_direct(setting, self.device))
        self.params = p = scene.simulation
        self.halo_layers = int(halo_layers)
        self.schedule = exchange_schedule(p.iterations, p.warm_start > 0.0, p.chebyshev_rho > 0.0, self.halo_layers,
                                          corrected=bool(self.scene.rigids))
        self.rebalance_tolerance = rebalance_tolerance
        self.capacity_factor = capacity_factor
        if self.device.is_cpu and not os.environ.get("PBF_WARP_CPU_THREADS"):
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            self.workers = max(1, cores // self.local_size)  # the node's cores shared out between its ranks
        else:
            self.workers = None
        lo, hi = np.array(scene.domain.lower, np.float64), np.array(scene.domain.upper, np.float64)
        self.axis = int(np.argmax(hi - lo))
        self.axis_range = (float(lo[self.axis]), float(hi[self.axis]))
        # [s] on this rank: the solver without the refreshes and the bodies' matching, the start-of-substep
        # exchange, the refreshes of the ghosts' x* and the bodies' matching (each with its waits for the other
        # ranks), the gathers on rank 0; and the CPU time of the calling thread in the solver, the refreshes and
        # the matching (the whole solver's with one CPU worker thread; unlike the wall times, not lengthened by
        # other processes taking the core)
        self.timings = dict.fromkeys(("exchange", "halo", "bodies", "solve", "gather", "solve_cpu", "halo_cpu",
                                      "bodies_cpu"), 0.0)
        self.rebalances = 0  # times the cuts were moved
        self.migrations = 0  # particles this rank handed to another owner
        self.grown = 0  # times this rank needed more particle slots

        def first_capacity(x):
            self.global_count = len(x)
            self.slabs = Slabs(self.axis, balanced_bounds(self._histogram(x[:, self.axis]), *self.axis_range,
                                                          self.size)[0])
            halo = self.slabs.within(x[:, self.axis], self._halo_width(0.0))
            held = (halo[0] <= self.rank) & (self.rank <= halo[1])  # owned, or ghosts here
            return self._capacity_for(int(held.sum()))

        with wp.ScopedDevice(self.device):
            self.model = _RankModel(scene, self.device, first_capacity)
            x0, v0, mat0 = self.model.global_particles
            self.global_material = mat0
            self.bodies = None  # the bodies' copy (pbf_warp.distributed_bodies), with rigid bodies
            if self.model.body_count:
                self.bodies = BodyExchange(self, self.model.global_fluid_count, self.model.global_body_of)
            self._mass_of_material = self.model.particle_mass_of_material()
            self._build_solver()
            wp.load_module(guards, device=self.device)
            wp.load_module(dk, device=self.device)
            self._nonfinite = wp.zeros(1, dtype=int, device=self.device)
            self._speed_max = wp.zeros(1, dtype=float, device=self.device)
        mine = np.nonzero(self.slabs.owner(x0[:, self.axis]) == self.rank)[0]
        self.owned = len(mine)
        self.ghosts = 0
        self._gid = np.zeros(self.model.particle_count, np.int32)
        self._write_local(x0[mine], v0[mine], np.zeros(len(mine), np.float32), mine.astype(np.int32))
        self._body_ids = (self.bodies.particle_body(np.arange(self.global_count, dtype=np.int32)) if self.bodies
                          else np.full(self.global_count, -1, np.int32))
        self.model.global_particles = None  # the rank keeps only the material of every particle id
        self._set_depth_floor(x0)  # the whole scene's depth
        self.substep_history: list[int] = []
        self.substeps_capped = 0
        self.max_speed = 0.0
        self.frame_dt = 1.0 / p.fps
        self.frame = 0
        self.use_graph = False
        self._graphs = {}
        self._frames_stepped = 0
        self._gathered = None
        self._hook = 0
        self._send_counts = np.zeros(self.size, np.int32)
        self._recv_counts = np.zeros(self.size, np.int32)

    # -- setup
    def _histogram(self, a: np.ndarray) -> np.ndarray:
        return np.histogram(a, bins=HISTOGRAM_BINS, range=self.axis_range)[0].astype(np.int64)

    def _halo_width(self, eps: float) -> float:
        """The halo [m]: halo_layers h, plus twice the largest predictor displacement eps [m] of the substep."""
        h = self.scene.particles.h
        return self.halo_layers * h + 2.0 * eps + 1e-6 * h

    def _capacity_for(self, count: int) -> int:
        return int(min(self.global_count, max(64, math.ceil(self.capacity_factor * count))))

    def _build_solver(self):
        """The solver (and State, and buffers) for the model's capacity, the active count set to it first."""
        m = self.model
        self.capacity = m.particle_count
        self.state = m.state()
        self.solver = SolverPBF(m, self.params, workers=self.workers)
        self.solver.hooks = self
        self._recv_x = wp.zeros(self.capacity, dtype=wp.vec3, device=self.device)
        self._host_recv = self.transfer.host_buffer(self.capacity)
        self._send_buffers(self.capacity)

    def _send_buffers(self, count: int):
        """Room for `count` ghosts lent to other ranks (a particle near several thin slabs is lent to each)."""
        self._send_index = wp.zeros(count, dtype=int, device=self.device)
        self._send_x = wp.zeros(count, dtype=wp.vec3, device=self.device)
        self._host_send = self.transfer.host_buffer(count)

    def _grow(self, count: int):
        """More particle slots than `count` (a new Model and solver; the caller writes every particle again)."""
        capacity = self._capacity_for(count)
        self.grown += 1
        body_x, body_r = self.solver.body_x, self.solver.body_r  # the last match's, for body_transforms()
        with wp.ScopedDevice(self.device):
            self.solver.launch.close()
            self.model = _RankModel(self.scene, self.device, capacity, multiphase=self.model.multiphase)
            self._build_solver()
            wp.copy(self.solver.body_x, body_x)
            wp.copy(self.solver.body_r, body_r)
        self._gid = np.zeros(capacity, np.int32)

    # -- host views of the rank's arrays
    def _host(self, a: wp.array, n: int) -> np.ndarray:
        """A numpy copy of a[:n] (only those n copied from a CUDA device)."""
        return a[:n].numpy().copy()

    def _put(self, a: wp.array, values: np.ndarray):
        """a[:len(values)] = values (converted to a's type), through Warp's copy on every device. Between substeps
        every array read here (the State, the model's materials and masses, the solver's lam_acc and density) is
        in particle order: SolverPBF's commit scatters its slot-ordered scratch back."""
        if len(values):
            a[: len(values)].assign(np.ascontiguousarray(values))

    def _write_local(self, x, v, lam_acc, gid, ghosts: int = 0):
        """The rank's particles (owned first, then `ghosts` ghosts): positions [m], velocities [m/s], warm-start
        lambda sums [m^2] and ids; their materials and masses follow from the ids."""
        n = len(gid)
        if n > self.capacity:
            self._grow(n)
        self.model.particle_count = n
        self.owned, self.ghosts = n - ghosts, ghosts
        mat = self.global_material[gid]
        self._put(self.state.particle_x, x)
        self._put(self.state.particle_v, v)
        self._put(self.model.particle_material, mat)
        self._put(self.model.particle_mass, self._mass_of_material[mat])
        self._put(self.solver.lam_acc, lam_acc)
        self._gid[:n] = gid
        if self.bodies is not None:
            self._put(self.model.particle_body, self.bodies.particle_body(gid))
            self.bodies.hold(gid, self.owned, x)

    # -- MPI
    def _alltoallv(self, send: np.ndarray, counts: np.ndarray, words: int, mpi_type):
        """Every rank sends counts[d] records (rows of `words` values of send, grouped by destination d in rank
        order) to rank d; returns the records received, grouped by source, and how many came from each."""
        counts = np.ascontiguousarray(counts, np.int32)
        recv_counts = np.zeros(self.size, np.int32)
        self.comm.Alltoall(counts, recv_counts)
        recv = np.empty((int(recv_counts.sum()), words), send.dtype)
        sd = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
        rd = np.concatenate([[0], np.cumsum(recv_counts)[:-1]]).astype(np.int32)
        self.comm.Alltoallv([np.ascontiguousarray(send), (counts * words, sd * words), mpi_type],
                            [recv, (recv_counts * words, rd * words), mpi_type])
        return recv, recv_counts

    def _redistribute(self, dt: float):
        """Start of a substep: migration to the owners, then the ghosts of every rank's halo."""
        MPI = self.MPI
        t0 = time.perf_counter()
        n = self.owned
        x = self._host(self.state.particle_x, n)
        v = self._host(self.state.particle_v, n)
        lam = self._host(self.solver.lam_acc, n).astype(np.float32)
        gid = self._gid[:n].copy()
        g = np.array(self.params.gravity, np.float32)
        eps_local = np.array([float(np.sqrt((((v + g * dt) * dt) ** 2).sum(1).max())) if n else 0.0])
        eps = np.zeros(1)
        self.comm.Allreduce(eps_local, eps, op=MPI.MAX)
        rec = np.empty((n, _RECORD), np.int32)
        rec[:, 0:3] = _float_bits(x)
        rec[:, 3:6] = _float_bits(v)
        rec[:, 6] = _float_bits(lam)
        rec[:, 7] = gid
        # (i) migration
        owner = self.slabs.owner(x[:, self.axis])
        leave = np.nonzero(owner != self.rank)[0]
        leave = leave[np.argsort(owner[leave], kind="stable")]
        self.migrations += len(leave)
        arrived, _ = self._alltoallv(rec[leave], np.bincount(owner[leave], minlength=self.size), _RECORD, MPI.INT32_T)
        keep = np.ones(n, bool)
        keep[leave] = False
        own = np.concatenate([rec[keep], arrived])
        # (ii) ghosts
        a = np.ascontiguousarray(own[:, self.axis]).view(np.float32)
        first, last = self.slabs.within(a, self._halo_width(float(eps[0])))
        lists, counts = [], np.zeros(self.size, np.int32)
        for d in range(int(first.min(initial=self.rank)), int(last.max(initial=self.rank)) + 1):
            if d != self.rank:
                sel = np.nonzero((first <= d) & (d <= last))[0]
                lists.append(sel)
                counts[d] = len(sel)
        send_index = np.concatenate(lists).astype(np.int32) if lists else np.zeros(0, np.int32)
        ghosts, recv_counts = self._alltoallv(own[send_index], counts, _RECORD, MPI.INT32_T)
        local = np.concatenate([own, ghosts])
        self._write_local(local[:, 0:3].view(np.float32), local[:, 3:6].view(np.float32),
                          local[:, 6].view(np.float32), local[:, 7].copy(), ghosts=len(ghosts))
        if len(send_index) > self._send_index.shape[0]:
            self._send_buffers(int(math.ceil(self.capacity_factor * len(send_index))))
        self._put(self._send_index, send_index)
        self._send_counts, self._recv_counts = counts, recv_counts
        self._hook = 0
        self.timings["exchange"] += time.perf_counter() - t0

    def after_delta(self, solver: SolverPBF):
        """SolverPBF's hook after a delta p pass: refresh the ghosts' x* from their owners where the schedule says."""
        k = self._hook
        self._hook += 1
        if not self.schedule[k]:
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        MPI, d, t = self.MPI, self.device, self.transfer
        slot = solver.slot_of  # particle -> slot of the solver's scratch within this substep
        ns, nr = int(self._send_counts.sum()), int(self._recv_counts.sum())
        if ns:
            wp.launch(dk.gather_vec3, ns, [solver.x_pred, self._send_index, slot], [self._send_x], device=d)
        sd = np.concatenate([[0], np.cumsum(self._send_counts)[:-1]]).astype(np.int32)
        rd = np.concatenate([[0], np.cumsum(self._recv_counts)[:-1]]).astype(np.int32)
        self.comm.Alltoallv([t.outgoing(self._send_x, self._host_send, ns), (self._send_counts * 3, sd * 3), MPI.FLOAT],
                            [t.incoming(self._recv_x, self._host_recv), (self._recv_counts * 3, rd * 3), MPI.FLOAT])
        t.arrived(self._recv_x, self._host_recv, nr)
        if nr:
            wp.launch(dk.scatter_vec3, nr, [self._recv_x, self.owned, slot], [solver.x_pred], device=d)
        self.timings["halo"] += time.perf_counter() - t0
        self.timings["halo_cpu"] += time.thread_time() - c0

    def match_bodies(self, solver: SolverPBF):
        """SolverPBF's hook in place of its shape matching: the bodies matched over every rank's particles."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.bodies.match(solver)
        self.timings["bodies"] += time.perf_counter() - t0
        self.timings["bodies_cpu"] += time.thread_time() - c0

    def _idle_substep(self):
        """A substep on a rank that holds no particle: it joins the other ranks' collectives, in the solver's order."""
        if self.params.warm_start > 0.0:
            self.after_delta(self.solver)
        for _ in range(self.params.iterations):
            self.after_delta(self.solver)
            if self.bodies is not None:
                self.match_bodies(self.solver)

    # -- stepping
    @property
    def particle_count(self) -> int:
        """Particles in the whole scene."""
        return self.global_count

    def _simulate_frame(self, substeps: int):
        dt = self.frame_dt / substeps
        self._nonfinite.zero_()
        self._speed_max.zero_()
        for _ in range(substeps):
            self._redistribute(dt)
            t0, c0 = time.perf_counter(), time.thread_time()
            comm0 = self.timings["halo"] + self.timings["bodies"]
            ccpu0 = self.timings["halo_cpu"] + self.timings["bodies_cpu"]
            if self.model.particle_count:
                self.solver.step(self.state, self.state, dt)
            else:  # nothing here, but the other ranks' refreshes are collective
                self._idle_substep()
            if self.params.max_speed is not None:
                self.solver.launch(guards.clamp_speed, self.owned, [self.params.max_speed], [self.state.particle_v])
            wp.launch(guards.check_state, self.owned, [self.state.particle_x, self.state.particle_v,
                                                       self.solver.lam_acc], [self._nonfinite, self._speed_max],
                      device=self.device)
            wp.synchronize_device(self.device)
            # the refreshes and the bodies' matching apart
            self.timings["solve"] += time.perf_counter() - t0 - (self.timings["halo"] + self.timings["bodies"] - comm0)
            self.timings["solve_cpu"] += (time.thread_time() - c0
                                          - (self.timings["halo_cpu"] + self.timings["bodies_cpu"] - ccpu0))

    def step(self):
        """Advance one frame on every rank (collective); the CFL substeps of the next frame from the largest speed
        of all ranks, and the cuts moved if the load drifted."""
        MPI = self.MPI
        substeps = self.substeps
        with wp.ScopedDevice(self.device):
            self._simulate_frame(substeps)
        self._frames_stepped += 1
        local = np.array([float(self._nonfinite.numpy()[0]), float(self._speed_max.numpy()[0])])
        glob = np.zeros(2)
        self.comm.Allreduce(local, glob, op=MPI.MAX)
        if glob[0] > 0:
            raise self._divergence(self.frame + 1, substeps)
        self.frame += 1
        self.substep_history.append(substeps)
        self.max_speed = float(glob[1])
        self.substeps = self._next_substeps(self.max_speed)
        self._rebalance()

    def owned_counts(self) -> np.ndarray:
        """Particles each rank owns, shape [size] (collective)."""
        return np.array(self.comm.allgather(self.owned), np.int64)

    def _rebalance(self):
        counts = self.owned_counts()
        if counts.sum() != self.global_count:
            raise RuntimeError(f"distributed run: {counts.sum()} particles owned, the scene has {self.global_count}")
        if counts.max() <= (1.0 + self.rebalance_tolerance) * counts.mean():
            return  # (every rank computes the same counts, so all take the same branch)
        x = self._host(self.state.particle_x, self.owned)
        hist = np.zeros(HISTOGRAM_BINS, np.int64)
        self.comm.Allreduce(self._histogram(x[:, self.axis]), hist, op=self.MPI.SUM)
        bounds, predicted = balanced_bounds(hist, *self.axis_range, self.size)
        if predicted.max() < 0.99 * counts.max():  # only for a real gain (a lattice plane is not split)
            self.slabs = Slabs(self.axis, bounds)
            self.rebalances += 1

    # -- output
    def gather(self):
        """Collect every particle's id, position [m], velocity [m/s], density [kg/m^3] and lambda sum [m^2] on
        rank 0 (collective); there ``positions()`` and the others then return them in id order."""
        t0 = time.perf_counter()
        n = self.owned
        mine = np.empty((n, 9), np.int32)
        mine[:, 0:3] = _float_bits(self._host(self.state.particle_x, n))
        mine[:, 3:6] = _float_bits(self._host(self.state.particle_v, n))
        mine[:, 6] = _float_bits(self._host(self.solver.density, n))
        mine[:, 7] = _float_bits(self._host(self.solver.lam_acc, n))
        mine[:, 8] = self._gid[:n]
        counts = np.array(self.comm.gather(n, root=0) or [0], np.int32)
        if self.rank == 0:
            allp = np.empty((int(counts.sum()), 9), np.int32)
            displs = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
            self.comm.Gatherv(mine, [allp, (counts * 9, displs * 9), self.MPI.INT32_T], root=0)
            allp = allp[np.argsort(allp[:, 8], kind="stable")]
            as_float = lambda a: np.ascontiguousarray(a).view(np.float32)  # noqa: E731
            self._gathered = {"id": allp[:, 8].copy(), "x": as_float(allp[:, 0:3]), "v": as_float(allp[:, 3:6]),
                              "rho": as_float(allp[:, 6]), "lam": as_float(allp[:, 7])}
        else:
            self.comm.Gatherv(mine, None, root=0)
            self._gathered = None
        self.timings["gather"] += time.perf_counter() - t0
        return self._gathered

    def positions(self):
        return None if self._gathered is None else self._gathered["x"].copy()

    def velocities(self):
        return None if self._gathered is None else self._gathered["v"].copy()

    def densities(self):
        return None if self._gathered is None else self._gathered["rho"].copy()

    def lambda_sums(self):
        return None if self._gathered is None else self._gathered["lam"].copy()

    def _restore(self, x: np.ndarray, v: np.ndarray, lam_acc: np.ndarray, density: np.ndarray):
        """The whole scene's state in id order (a checkpoint's, given to every rank; collective): the cuts placed
        for it, and each rank takes the particles it owns."""
        self.slabs = Slabs(self.axis, balanced_bounds(self._histogram(x[:, self.axis]), *self.axis_range,
                                                      self.size)[0])
        mine = np.nonzero(self.slabs.owner(x[:, self.axis]) == self.rank)[0]
        self._write_local(x[mine], v[mine], lam_acc[mine], mine.astype(np.int32))
        self._put(self.solver.density, np.asarray(density, np.float32)[mine])
        self._gathered = None

    def particle_ids(self):
        """The ids gathered last (rank 0): 0 .. N-1, each once, if no particle was lost or duplicated."""
        return None if self._gathered is None else self._gathered["id"].copy()

    def material_ids(self) -> np.ndarray:
        return self.global_material.copy()

    def body_ids(self) -> np.ndarray:
        return self._body_ids.copy()

    # Simulator.run's loop, collective: rank 0 alone writes the stage (and shows the progress bar), every rank
    # gathers after each frame (rank 0 then has the particles: the stage, checkpoints), and rank 0's stop answer is
    # sent to all, so that every rank leaves the loop at the same frame
    @property
    def _writes_output(self) -> bool:
        return self.rank == 0

    def _frame_done(self):
        self.gather()

    def _stop_requested(self, stop) -> bool:
        return bool(self.comm.bcast(bool(self.rank == 0 and stop is not None and stop()), root=0))

    def timing_summary(self) -> str:
        """One line (collective; rank 0's is complete): each phase's largest time over the ranks [s], the particles
        and ghosts each rank holds, the rebalances and migrations."""
        keys = ("solve", "exchange", "halo", "gather") + (("bodies",) if self.bodies is not None else ())
        worst = np.zeros(len(keys))
        self.comm.Allreduce(np.array([self.timings[k] for k in keys]), worst, op=self.MPI.MAX)
        owned, ghosts = self.comm.gather(self.owned, root=0), self.comm.gather(self.ghosts, root=0)
        migrations = self.comm.allreduce(self.migrations)
        if self.rank != 0:
            return ""
        times = ", ".join(f"{k} {t:.2f} s" for k, t in zip(keys, worst))
        return (f"{self.size} ranks, axis {'xyz'[self.axis]}: owned {owned}, ghosts {ghosts}; slowest rank: {times}; "
                f"{self.rebalances} rebalances, {migrations} migrations")

    def close(self):
        self.solver.launch.close()
