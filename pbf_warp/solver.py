"""The PBF solver: scratch buffers and the fixed launch sequence of one substep."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels import grid as cell_grid
from .kernels import pbf, rigid
from .launch import Launcher
from .model import Model, State
from .scene import SimulationParams
from .sph import KernelCoefficients, poly6

HASH_GRID_MAX_DIM = 128
# cells of h / CELL_SPLIT[axis] [m]: the search visits every cell within h, so finer cells mean fewer candidates
# but more cells to look up (benchmarks/neighbor_build.py --splits measures both)
CELL_SPLIT = (1, 1, 1)
MAX_NEIGHBORS = 64  # list capacity; the rest lattice has 26 neighbours within h


def hash_grid_dims(domain, h) -> list[int]:
    """Cells of the hash grid along each axis: the domain [m] in cells of h [m] (one size, or one an axis), at most
    HASH_GRID_MAX_DIM."""
    extent = [u - l for u, l in zip(domain.upper, domain.lower)]
    cell = list(h) if hasattr(h, "__len__") else [h] * 3
    return [max(1, min(HASH_GRID_MAX_DIM, int(math.ceil(e / w)) + 1)) for e, w in zip(extent, cell)]


class CellGrid:
    """The neighbour search's cell grid (kernels/grid.py): cells of h [m] over the domain, at most
    HASH_GRID_MAX_DIM an axis (longer axes wrap around), for up to ``capacity`` particles; everything allocated
    here, once. ``build(x, n)`` sorts the first n particles by cell: afterwards ``point_id[s]`` is the particle in
    slot s, and ``grid`` (the kernels' CellGrid struct) finds each cell's slots. split: cells of h / split[axis]
    (default CELL_SPLIT)."""

    def __init__(self, domain, h: float, capacity: int, device, launch: Launcher, split=None):
        split = split or CELL_SPLIT
        cell = [h / k for k in split]
        dims = hash_grid_dims(domain, cell)
        extent = [u - l for u, l in zip(domain.upper, domain.lower)]
        g = cell_grid.CellGrid()
        g.lower = wp.vec3(*domain.lower)
        g.cell = wp.vec3(*cell)
        g.inv_cell = wp.vec3(*[1.0 / w for w in cell])
        g.dims = wp.vec3i(*dims)
        g.wrap = wp.vec3i(*[1 if e >= d * w else 0 for e, d, w in zip(extent, dims, cell)])
        g.count = capacity
        cells = math.prod(dims)
        self.key = wp.zeros(2 * capacity, dtype=int, device=device)  # the radix sort needs twice the count
        self.point_id = wp.zeros(2 * capacity, dtype=int, device=device)
        g.key, g.point_id = self.key, self.point_id
        g.start = wp.zeros(cells, dtype=int, device=device)  # start = end = 0: every cell empty
        g.end = wp.zeros(cells, dtype=int, device=device)
        self.grid = g
        self.end_bit = max(1, (cells - 1).bit_length())  # the bits a cell index takes: fewer radix passes
        self.launch = launch

    def build(self, x: wp.array, n: int):
        """Sort the first n particles of x [m] (particle order) by cell."""
        g = self.grid
        g.count = n
        self.launch(cell_grid.cell_keys, n, [g, x], [self.key, self.point_id])
        wp.utils.radix_sort_pairs(self.key, self.point_id, n, 0, self.end_bit)
        # every cell empty, then the occupied ones' ranges: so a lookup reads start and end alone (memsets, which a
        # CUDA graph captures; 8 bytes a cell)
        g.start.zero_()
        g.end.zero_()
        self.launch(cell_grid.cell_ranges, n, [g], [g.start, g.end])


class SolverPBF:
    """Position Based Fluids (Macklin & Müller 2013) with a fixed iteration count.

    Everything is allocated here, once; :meth:`step` launches kernels only, with no host synchronisation, so a
    frame of steps can be captured as a CUDA graph. ``step(state_in, state_out, dt)`` keeps no time of its own;
    ``state_in`` and ``state_out`` may be the same State.

    max_neighbors: capacity of the per-substep neighbour lists; neighbours beyond it are counted
    (:attr:`neighbor_overflow`). workers: CPU threads a launch is split over (default: every core).
    """

    def __init__(self, model: Model, params: SimulationParams, *, max_neighbors: int = MAX_NEIGHBORS,
                 workers: int | None = None):
        self.model = model
        self.iterations = params.iterations
        self.warm_start = params.warm_start
        n, d = model.particle_count, model.device
        h = model.smoothing_radius
        self.launch = Launcher(d, workers)
        # Optional: an object whose after_delta(solver) is called after every delta p pass (the warm pass's and each
        # iteration's), when solver.x_pred holds the new positions; a distributed run refreshes its ghosts there
        # (pbf_warp.distributed). With rigid bodies, its match_bodies(solver) then does the shape matching in place
        # of _shape_match (pbf_warp.distributed_bodies: a body's particles may be on several processes).
        # model.particle_count may be lowered below the capacity allocated here: every launch and the hash grid then
        # take only the first particle_count particles.
        self.hooks = None
        # the neighbour passes compiled for one material, for several, or for several with rigid bodies, and on the
        # CPU with the pair factors that lambda and vorticity keep for delta p and confinement (kernels/pbf.py
        # neighbor_passes)
        if not model.multiphase:
            self.passes = pbf.ONE_MATERIAL if d.is_cuda else pbf.ONE_MATERIAL_CPU
        elif model.body_count == 0:
            self.passes = pbf.SEVERAL_MATERIALS if d.is_cuda else pbf.SEVERAL_MATERIALS_CPU
        else:
            self.passes = pbf.WITH_BODIES if d.is_cuda else pbf.WITH_BODIES_CPU
        # the list build: on the CPU with its candidate loop in C++ (kernels/pbf.py APPEND_NATIVE)
        self.build_neighbors = pbf.build_neighbors if d.is_cuda else pbf.build_neighbors_native
        wp.load_module(pbf, device=d)  # compile before any threaded launch
        wp.load_module(cell_grid, device=d)
        for kernel in (*vars(self.passes).values(), self.build_neighbors):
            # a CPU launch runs the block_dim 1 build (Warp's default there), so load that one, not the module's
            # default of 256, which no launch here uses
            if isinstance(kernel, wp.Kernel):
                kernel.module.load(d, block_dim=1 if d.is_cpu else None)
        if model.body_count:
            wp.load_module(rigid, device=d)

        # Solver scratch, apart from the State (as SPlisHSPlasH keeps m_lambda apart from m_x). Within a substep
        # the particle data is in the hash grid's cell order ("slots", kernels/pbf.py sort_by_cell), so that the
        # neighbour passes read memory that lies together; only x_grid, lam_acc and density, like the State,
        # are in particle order.
        self.x_grid = wp.zeros(n, dtype=wp.vec3, device=d)  # x* in particle order, for the hash grid [m]
        self.omega = self.x_grid  # vorticity [1/s], slots: the same memory, free once the lists are built
        # grad phi of the walls and colliders [1/m], slots, from each lambda pass for the delta p pass after it: the
        # same memory again, used only between the list build and the vorticity pass
        self.wall_grad = self.x_grid
        self.slot_of = wp.zeros(n, dtype=int, device=d)  # particle index -> its slot this substep
        self.x_start = wp.zeros(n, dtype=wp.vec3, device=d)  # x at the start of the substep, slots [m]
        # (|omega| [1/s], V = m / rho [m^3], 0) per slot, from the vorticity pass for the confinement pass: the same
        # memory as x_start, which nothing reads after the velocity update
        self.omega_vol = self.x_start
        self.x_pred = wp.zeros(n, dtype=wp.vec3, device=d)  # x*, slots [m]
        self.x_iter = wp.zeros(n, dtype=wp.vec3, device=d)  # x* + delta p, Jacobi double buffer, slots [m]
        self.x_cheb = wp.zeros(n, dtype=wp.vec3, device=d)  # x_{k-1} of the Chebyshev semi-iteration, slots [m]
        self.volume_solve = wp.zeros(n, dtype=float, device=d)  # m / rho [m^3] of the latest lambda pass, slots
        self.density_s = wp.zeros(n, dtype=float, device=d)  # rho [kg/m^3] at the committed positions, slots
        self.density = wp.zeros(n, dtype=float, device=d)  # the same in particle order
        self.lam = wp.zeros(n, dtype=float, device=d)  # lambda [m^2], slots
        # m lambda [kg m^2], slots, for the several-material delta p (kernels/pbf.py compute_delta_and_collide);
        # empty for one material
        self.lam_mass = wp.zeros(n if model.multiphase else 0, dtype=float, device=d)
        # lambda summed over a substep, warm pass included, slots [m^2] (m lambda [kg m^2] for several materials)
        self.lam_acc_s = wp.zeros(n, dtype=float, device=d)
        # its neighbourhood average, in particle order [m^2]: the next substep's warm start, and checkpoints
        # (compute_vorticity writes the average into lam, free by then, and commit scatters it here)
        self.lam_acc = wp.zeros(n, dtype=float, device=d)
        self.v_a = wp.zeros(n, dtype=wp.vec3, device=d)  # velocity buffers [m/s], slots: v_b holds v at the start
        self.v_b = wp.zeros(n, dtype=wp.vec3, device=d)  # of the substep, v_a after the solve, v_b the final v
        # v + dt f of vorticity confinement alone [m/s], slots: only when keep_confined_velocity() asked for it
        self.v_confined = wp.empty(0, dtype=wp.vec3, device=d)
        # the particles' constants in slot order: the model's table with its per-particle arrays sorted
        ps = pbf.Particles()
        for name in pbf.Particles.vars:  # every field of the model's, then the per-particle ones replaced
            setattr(ps, name, getattr(model.particles, name))
        ps.mass = wp.zeros(n, dtype=float, device=d)
        ps.material = wp.zeros(n, dtype=int, device=d)
        ps.body = wp.zeros(n, dtype=int, device=d)
        ps.grad_corr = wp.zeros(n if ps.corrected else 1, dtype=wp.mat33, device=d)  # kernel gradient correction
        self.particles = ps
        nb_bodies = max(model.body_count, 1)
        self.body_x = wp.zeros(nb_bodies, dtype=wp.vec3, device=d)  # bodies' centres of mass [m], last match
        self.body_r = wp.zeros(nb_bodies, dtype=wp.mat33, device=d)  # bodies' rotations from the rest shape, last match
        self.body_q = wp.zeros(nb_bodies, dtype=wp.quat, device=d)  # the same as quaternions (body_transforms)
        if model.body_count:  # the rest pose, until the first substep matches the bodies
            self.body_x.assign(model.body_rest_centers())
            self.body_r.assign(np.tile(np.eye(3, dtype=np.float32), (model.body_count, 1, 1)))

        self.cells = CellGrid(model.scene.domain, h, n, d, self.launch)
        nb = pbf.Neighbors()
        nb.count = wp.zeros(n, dtype=int, device=d)
        if d.is_cuda:  # slot-major storage, so that neighbouring threads read neighbouring words
            nb.index = wp.zeros((max_neighbors, n), dtype=int, device=d).transpose()
        else:  # one particle's list contiguous, for the CPU's caches
            nb.index = wp.zeros((n, max_neighbors), dtype=int, device=d)
        # each entry's spiky gradient factor from the lambda (vorticity) pass, for the delta p (confinement) pass after
        # it: the CPU's passes only
        nb.factor = wp.zeros((0, 0) if d.is_cuda else nb.index.shape, dtype=float, device=d)
        # which particles have a neighbour of another material (the several-material passes without bodies mark
        # them in the first lambda pass of a substep: neighbor_passes' interface mark); 0 elsewhere, which is true
        # of one material (4 bytes a particle)
        nb.mixed = wp.zeros(n, dtype=int, device=d)
        # each slot's material as a byte (sort_by_cell; Model refuses more than MAX_MATERIALS), which the
        # several-material passes read of a neighbour instead of four bytes of Particles.material
        nb.material = wp.zeros(n if model.multiphase else 0, dtype=wp.uint8, device=d)
        self.neighbors = nb

        # Chebyshev weights omega_k (Wang 2015, Eq. (12)) for the spectral radius estimate rho of the Jacobi
        # iteration; rho = 0 gives omega_k = 1, plain Jacobi
        rho2 = params.chebyshev_rho**2
        self.chebyshev = params.chebyshev_rho > 0.0
        self.chebyshev_omega = []
        w = 1.0
        for k in range(self.iterations):
            w = 1.0 if k == 0 else (2.0 / (2.0 - rho2) if k == 1 else 4.0 / (4.0 - rho2 * w))
            self.chebyshev_omega.append(w)

        k = KernelCoefficients(h)
        lattice = model.lattice
        c = pbf.SolverConstants()
        c.dt = 0.0
        c.h = h
        c.h2 = h * h
        c.poly6_coef = k.poly6
        c.poly6_zero = k.poly6 * h**6
        c.spiky_coef = k.spiky
        c.radius = model.particle_radius
        c.relaxation = params.relaxation * lattice.grad_sum
        # s_corr (Eq. 13) is per material: Model.material_scorr_*
        c.over_relaxation = params.over_relaxation
        c.contact_margin = 0.01 * model.particle_radius
        c.contact2 = (2.0 * model.particle_radius) ** 2
        c.cohesion_coef = 32.0 / (math.pi * h**9)
        c.moment = lattice.moment
        self.constants = c

    def step(self, state_in: State, state_out: State, dt: float):
        """Advance by one substep dt [s]: the launch sequence of DESIGN.md, top to bottom."""
        self.constants.dt = dt
        self._predict(state_in, dt)  # 1. external forces, x* = x + dt v
        self._find_neighbors(state_in)  # 2. cell grid on x*, data sorted by cell, neighbour lists
        self._correct_gradient()  # (with rigid bodies: the kernel gradient correction on x*)
        self._warm_start()  # 3. the pressure carried from the last substep, then
        for it in range(self.iterations):  # a fixed number of times:
            self._lambda(it)  # lambda,
            self._delta(it)  # delta p and collisions,
            if self.hooks is not None:
                self.hooks.after_delta(self)
            self._shape_match()  # then rigid bodies made rigid again
        self._update_velocity()  # 4. v = (x* - x) / dt, contacts,
        self._vorticity()  # vorticity (and density, and the next warm start),
        self._confine_and_smooth()  # vorticity confinement and XSPH
        self._commit(state_out)  # 5. x = x*, back in particle order

    # -- the steps, each a launch or two
    def _predict(self, state_in: State, dt: float):
        m = self.model
        self.launch(pbf.predict_positions, m.particle_count, [state_in.particle_x, state_in.particle_v, m.gravity, dt],
                    [self.x_grid])

    def _find_neighbors(self, state_in: State):
        n, d = self.model.particle_count, self.model.device
        self.cells.build(self.x_grid, n)
        self._sort_by_cell(state_in, self.cells.point_id)
        self.launch(self.build_neighbors, n, [self.cells.grid, self.x_pred, self.constants, 0 if d.is_cuda else 1],
                    [self.neighbors.count, self.neighbors.index])

    def _sort_by_cell(self, state_in: State, point_id: wp.array):
        """Gather the particle data into slot order, slot s holding particle point_id[s] (kernels/pbf.py
        sort_by_cell): the cell grid's order in a substep, another order where a benchmark builds its own."""
        m, ps = self.model, self.particles
        self.launch(pbf.sort_by_cell, m.particle_count,
                    [point_id, self.x_grid, state_in.particle_x, state_in.particle_v, self.lam_acc,
                     max(self.warm_start, 0.0), m.particle_mass, m.particle_material, m.particle_body],
                    [self.slot_of, self.x_pred, self.x_start, self.v_b, self.lam, self.lam_mass, ps.mass, ps.material,
                     ps.body, self.neighbors.material])

    def _correct_gradient(self):
        if not self.particles.corrected:
            return
        self.launch(pbf.correct_gradient, self.model.particle_count,
                    [self.neighbors, self.x_pred, self.particles, self.model.boundary, self.constants],
                    [self.particles.grad_corr])

    def _warm_start(self):
        # lam holds the warm-start lambda, gathered by sort_by_cell (zero without a warm start)
        c, n, ps = self.constants, self.model.particle_count, self.particles
        if self.warm_start <= 0.0:
            return
        self.launch(self.passes.compute_delta_and_collide, n,
                    [self.neighbors, self.x_start, self.x_pred, self.lam, self.lam_mass, self.wall_grad, ps,
                     self.model.boundary, c, 0.0, 0], [self.x_iter])
        self.x_pred, self.x_iter = self.x_iter, self.x_pred
        if self.hooks is not None:
            self.hooks.after_delta(self)

    def _lambda(self, it: int):
        m, c, n = self.model, self.constants, self.model.particle_count
        self.launch(self.passes.compute_lambda, n,
                    [self.neighbors, self.x_pred, self.particles, m.boundary, c, 1 if it == 0 else 0],
                    [self.volume_solve, self.lam, self.lam_acc_s, self.wall_grad, self.lam_mass])

    def _delta(self, it: int):
        m, c, n = self.model, self.constants, self.model.particle_count
        self.launch(self.passes.compute_delta_and_collide, n,
                    [self.neighbors, self.x_start, self.x_pred, self.lam, self.lam_mass, self.wall_grad,
                     self.particles, m.boundary, c, 1.0, 1], [self.x_iter])
        if not self.chebyshev:
            self.x_pred, self.x_iter = self.x_iter, self.x_pred
        elif it == 0:  # x_k becomes x_{k-1}, the Jacobi iterate becomes x_k
            self.x_cheb, self.x_pred, self.x_iter = self.x_pred, self.x_iter, self.x_cheb
        else:  # x_cheb holds x_{k-1}; it becomes x_{k+1}, and x_k becomes the next x_{k-1}
            self.launch(pbf.chebyshev_combine, n,
                        [self.x_start, self.x_iter, self.chebyshev_omega[it], m.boundary, c], [self.x_cheb])
            self.x_cheb, self.x_pred = self.x_pred, self.x_cheb

    def _shape_match(self):
        m = self.model
        if m.body_count == 0:
            return
        if self.hooks is not None:  # the bodies' particles are spread over several processes
            self.hooks.match_bodies(self)
            return
        # one thread per body: it is a single launch below the Launcher's split size
        self.launch(rigid.match_bodies, m.body_count,
                    [m.bodies, self.slot_of, self.x_pred, self.x_start, m.boundary, m.particle_radius],
                    [self.body_x, self.body_r])
        self.launch(rigid.apply_goal_positions, m.particle_count - m.fluid_count,
                    [m.particle_body, self.slot_of, m.body_rest, self.body_x, self.body_r, m.fluid_count], [self.x_pred])

    def _update_velocity(self):
        m = self.model
        self.launch(pbf.update_velocity, m.particle_count,
                    [self.x_start, self.x_pred, self.v_b, m.gravity, m.boundary, self.constants],
                    [self.v_a])

    def _vorticity(self):
        m, c, n, nb = self.model, self.constants, self.model.particle_count, self.neighbors
        self.launch(self.passes.compute_vorticity, n,
                    [nb, self.x_pred, self.v_a, self.particles, self.volume_solve, self.lam_acc_s, m.boundary, c],
                    [self.omega, self.density_s, self.lam, self.omega_vol])

    def _confine_and_smooth(self):
        c, n, nb = self.constants, self.model.particle_count, self.neighbors
        self.launch(self.passes.apply_confinement_and_xsph, n,
                    [nb, self.x_pred, self.v_a, self.omega, self.omega_vol, self.particles, c],
                    [self.v_b, self.v_confined])

    # the phases of step(), in order, for timing them one by one (pbf_warp.bench)
    PHASES = ("_predict", "_find_neighbors", "_correct_gradient", "_warm_start", "_lambda", "_delta", "_shape_match",
              "_update_velocity", "_vorticity", "_confine_and_smooth", "_commit")

    def _commit(self, state_out: State):
        self.launch(pbf.commit, self.model.particle_count,
                    [self.slot_of, self.x_pred, self.v_b, self.lam, self.density_s],
                    [state_out.particle_x, state_out.particle_v, self.lam_acc, self.density])

    def keep_confined_velocity(self):
        """From the next substep on, keep v + dt f of vorticity confinement alone in v_confined (slot order), for
        diagnostics; allocates once, outside any step."""
        if self.v_confined.shape[0] != self.x_pred.shape[0]:
            self.v_confined = wp.zeros_like(self.x_pred)

    # -- read-backs (outside a step)
    def body_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Each rigid body's centre of mass [m], shape (body_count, 3), and rotation from its rest shape as a unit
        quaternion (x, y, z, w), shape (body_count, 4), as of the last substep's final shape matching."""
        m = self.model
        if m.body_count == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32)
        self.launch(rigid.body_orientations, m.body_count, [self.body_r], [self.body_q])
        return self.body_x.numpy()[: m.body_count].copy(), self.body_q.numpy()[: m.body_count].copy()

    # -- diagnostics (these read back from the device)
    def in_particle_order(self, a: wp.array) -> np.ndarray:
        """One of the solver's slot-ordered arrays (x_pred, v_a, v_b, lam, ...) as of the last substep, read back
        in particle order."""
        return a.numpy()[self.slot_of.numpy()]

    def neighbor_counts(self) -> np.ndarray:
        """Neighbours within h of each particle at the last substep (in the grid's slot order)."""
        return self.neighbors.count.numpy().copy()

    @property
    def neighbor_overflow(self) -> int:
        """Neighbours that did not fit the lists at the last substep (0 unless max_neighbors is too small)."""
        counts = self.neighbors.count.numpy()
        return int(np.maximum(counts - self.neighbors.index.shape[1], 0).sum())
