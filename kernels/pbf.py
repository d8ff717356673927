# Position Based Fluids kernels, one per step of the launch sequence.
#
# Macklin & Müller 2013, "Position Based Fluids" (ACM TOG 32(4)), Algorithm 1. Each kernel cites the equation
# it implements. Physical values come in through SolverConstants and the material table; none is written here.
#
# Conventions: x_pred is the predicted position x*. Neighbours are found once per substep on x*
# (build_neighbors, over the cell grid of kernels/grid.py with cells of h) and kept as lists that every later
# pass reads. Particle data is sorted by grid cell every substep: after the grid is built on x*, sort_by_cell
# gathers every per-particle array into the grid's cell order (slot s holds particle point_id[s], and
# slot_of maps a particle back to its slot), the neighbour lists hold slots, and every pass of the substep reads
# and writes slot-ordered arrays, so that the particles a group of threads visits, and their neighbours, lie
# together in memory; commit scatters the results back to particle order. `offset` lets a launch be split into
# ranges (pbf_warp.launch). Particle volume V_j = m_j / rho_j weights the velocity-field estimates
# (vorticity, XSPH), so that their coefficients keep their meaning when the resolution changes; the two pair
# exchanges, XSPH and cohesion, take the pair's mean volume V_ij = (V_i + V_j) / 2, so that what i takes from j, j
# gives to i, and momentum is kept (with V_j alone, a half-cohesive block drifted; tests/test_invariants.py).
#
# Several materials share one density solve as in Macklin et al. 2014 ("Unified Particle Physics for Real-Time
# Applications", Sec. 7.1, fluids of different density): every particle has the lattice's rest volume V and the
# mass m_i = rho0_i V of its material, and
#  * the density is the number density scaled by the particle's own mass, rho_i = m_i sum_j W_ij (Solenthaler &
#    Pajarola 2008, "Density contrast SPH interfaces", Eq. (5)), so C_i = rho_i / rho0_i - 1 = V sum_j W_ij - 1:
#    a particle beside a lighter or heavier one reads no false compression or expansion at the interface (with
#    sum_j m_j W_ij the heavy side of an interface reads too little and the light side too much, by up to half the
#    density ratio, which opens a gap and drives spurious currents there);
#  * the position correction is mass weighted (Macklin et al. 2014, Eq. (2), inverse masses w = 1 / m): a
#    constraint moves light particles more than heavy ones, and momentum is conserved. The pressure force on a
#    particle then no longer scales with its mass while gravity does: that is buoyancy.
# lambda_i is kept relative to m_i (lambda_i = m_i lambda_i^abs, with the weights m_i / m_k), so that for particles
# of one mass every ratio is exactly 1 and the single-material solve is the 2013 paper's, bit for bit. Terms that
# differ between materials are compiled only into the passes for several materials (neighbor_passes(True), chosen
# when Model.multiphase): lambda weighs a pair by the masses only where they differ (a mass compare), and delta p
# and vorticity sum in mass units (m lambda per particle, see compute_delta_and_collide), so that their pair loops
# read a neighbour's mass only across an interface (s_corr's mean) or between rigid bodies.
# Rigid particles (pbf_warp.kernels.rigid) take part in this solve like any other, which couples them both ways.

from types import SimpleNamespace

import warp as wp

from .boundary import (Boundary, boundary_density, boundary_density_gated, boundary_moment, boundary_velocity,
                       project_collisions)
from .grid import CellGrid, cell_axis, cell_coord_of, cell_gap, cell_index, cell_slots
from .sph import cohesion_spline, poly6, spiky_factor, spiky_grad

# Compilation. On CUDA the module is built with fast math (approximate division and square root, denormals flushed
# to zero: float32 physics loses nothing it needs), with Warp's lean launches (default_grid_stride False: one thread
# an index and an early return instead of a grid-stride loop, which frees the loop's 64-bit counter), and the
# neighbour passes with a register cap: 32 a thread for lambda and delta p without bodies, 40 for the rest
# (uncapped they used 78-80, 37.5 % occupancy). On an H100 at 1M particles (benchmarks/pass_anatomy.py --variants,
# `pbf-warp bench --device cuda`, all in one session): fast math and a 64-register cap had cut lambda and delta p by
# 29-32 %; 48 registers instead of 64 took the substep from 3.90 to 3.58 ms; lean launches 3.58 -> 3.39, 40
# registers 3.41, both 3.20; 32 registers for all four passes 3.16 (lambda and delta p faster, confinement 0.31 ->
# 0.43 ms: it spills), so 32 for the two solve passes and 40 for the velocity passes: 2.98 ms (4M: 12.00 against
# 14.64). The solve passes with rigid bodies keep 40 (with the bodies' terms in them, 32 or 48 made the materials frame
# slower: 18.1 / 18.5 ms against 17.7); without those terms (neighbor_passes' bodies) the several-material ones take
# 32: the overhead bench's oil-on-water scene, a frame of 4 substeps replayed as a graph, 14.11 ms at 32 against
# 14.50 at 40, 14.58 at 36 and 15.26 for the passes with the bodies' terms at 40 (H100, 1M, same call). A cap on the
# list build was slower at 4M (40: 3.91 ms, 32: 4.34, uncapped 3.75). None of this changes the CPU build. Nothing
# here is differentiated, so no backward code is generated.
MODULE_OPTIONS = {"fast_math": True, "enable_backward": False, "default_grid_stride": False}
wp.set_module_options(MODULE_OPTIONS)
# At 32 registers the several-material delta p spilled inside its pair loop (cuobjdump -sass of the sm_90 build,
# which wp.compile_aot_module makes without a GPU): the squared rest spacing (2r)^2, computed before the loop, was
# reloaded from local memory for every pair within h, and s_corr's parameters for every pair closer than 2r. It now
# compares with SolverConstants.contact2 (an operand read from the constant bank, no register) and reads V and
# lambda_i after the loop instead of holding them over it; its hot path has no local loads left. One H200, 1M slab,
# same session (benchmarks/pass_variants.py): delta p 0.248 against 0.265 ms a launch; `pbf-warp bench --device cuda
# --overhead --sizes 1M --frames 60`: materials +9.1 / +9.6 % against +10.3 / +10.4 / +10.6 %.
# compute_lambda, compute_delta_and_collide, by neighbor_passes' variant: one material, several, with bodies
SOLVE_PASS_REGISTERS = {"one": 32, "several": 32, "bodies": 40}
# The velocity passes: compute_vorticity at 40; apply_confinement_and_xsph at 40, but 48 for several materials
# without bodies (since INTERFACE_LOOP, below; before it 64, as this paragraph tells), which spilled at 40 (H100,
# the 1M slab of `pbf-warp bench --overhead` after 3 frames, one pass on the oil-on-water state: 0.469 ms at 40
# registers, 0.419 at 48, 0.358 at 64, the one-material pass 0.269; the materials frame 13.69 ms against 14.26, bare
# 11.67; the several-material vorticity pass at 64 was slower, 0.294 against 0.261 ms a substep). The bodies' passes keep 40 (not measured at 64). Rechecked after the mass-unit
# passes (H200, the same state): confinement at 40 / 48 / 56 registers 0.417 / 0.375 / 0.373 ms against 0.353 at 64,
# lambda and delta p at 40 no faster than at 32. Then the confinement pass took the pairs across materials out of its
# loop (INTERFACE_LOOP), and 48 became the best (H100, the same state: 0.302 ms a substep against 0.345 for the
# pass before at 64, 0.311 at 40; the frame +11.4 % against +12.8 / +12.5 %).
VELOCITY_PASS_REGISTERS = 40  # compute_vorticity
CONFINEMENT_PASS_REGISTERS = {"one": 40, "several": 48, "bodies": 40}  # apply_confinement_and_xsph, by variant
# NEIGHBOR_LOOP: the loops over a neighbour list, and over a slot range in build_neighbors, are while loops whose
# counter steps right after the index is read, not `for k in range(n)`: Warp's C++ range iterator costs the CPU
# build a sixth of every neighbour pass (benchmarks/pass_anatomy.py, 64k, one thread: lambda 15.7 -> 13.1 ms, delta p
# 15.5 -> 13.0, list build 43.8 -> 38.0), while CUDA's compiler makes nearly the same code of both. The particle's
# own factor m_i / rho0_i is computed once before the loop; delta p applies it once after its loop, lambda per pair
# (summing lambda's terms without it changes only the rounding, but that alone tipped test_rest's surface gauge past
# its bound: the gauge sits within 0.1 % of it).


@wp.struct
class SolverConstants:
    """Constants of one substep, computed on the host (pbf_warp.solver.SolverPBF)."""

    dt: float  # substep [s]
    h: float  # smoothing radius [m]
    h2: float  # h^2 [m^2]
    poly6_coef: float  # 315 / (64 pi h^9) [1/m^9]
    poly6_zero: float  # W(0) = 315 / (64 pi h^3) [1/m^3]
    spiky_coef: float  # -45 / (pi h^6) [1/m^6]
    radius: float  # particle radius r [m]
    contact2: float  # (2 r)^2, the squared rest spacing [m^2]
    relaxation: float  # epsilon of Eq. (11) [1/m^2] = relative relaxation * lattice sum |grad C|^2
    over_relaxation: float  # factor omega on delta p (relaxation of the Jacobi update) [-]
    contact_margin: float  # distance beyond r at which a particle counts as touching a surface [m]
    cohesion_coef: float  # 32 / (pi h^9) of Akinci et al. 2013's cohesion spline [1/m^9]
    moment: float  # m, the rest lattice's gradient moment sum_j V x_ji (x) grad W_ij = m I [-] (RestLattice.moment)


@wp.struct
class Particles:
    """Per-particle constants and the material table (pbf_warp.model.Model)."""

    mass: wp.array(dtype=float)  # [kg], per particle
    material: wp.array(dtype=int)  # index into the material table, per particle
    body: wp.array(dtype=int)  # rigid body of the particle, -1 for fluid, per particle
    kind: wp.array(dtype=int)  # 0 fluid, 1 rigid, per material
    rest_density: wp.array(dtype=float)  # rho0 [kg/m^3], per material
    viscosity: wp.array(dtype=float)  # XSPH c [-], per material
    vorticity: wp.array(dtype=float)  # vorticity confinement epsilon [m/s], per material
    cohesion: wp.array(dtype=float)  # surface tension kappa [m/s^2], per material
    scorr_k: wp.array(dtype=float)  # k of Eq. (13) in lambda's unit [m^2], per material
    scorr_n: wp.array(dtype=float)  # exponent n of Eq. (13) [-], per material
    scorr_inv_wq: wp.array(dtype=float)  # 1 / W(dq) [m^3], per material
    scorr_rest: wp.array(dtype=float)  # (W(2r) / W(dq))^n, the rest spacing's s_corr, subtracted [-], per material
    multiphase: int  # 1 when particle masses differ (several densities or rigid bodies): the mass-weighted terms
    corrected: int  # 1: the pressure pair terms use the corrected kernel gradient (correct_gradient), 0: not
    grad_corr: wp.array(dtype=wp.mat33)  # the correction L_i [-], per slot (correct_gradient), where corrected


@wp.struct
class Neighbors:
    """Neighbour lists of one substep. count[s] is the number of particles within h of the particle in slot s
    (itself excluded); index[s, k], k < min(count[s], index.shape[1]), are their slots. A count above the
    list's capacity is kept as it is, so overflow is counted, never hidden (SolverPBF.neighbor_overflow)."""

    count: wp.array(dtype=int)
    index: wp.array2d(dtype=int)
    # the spiky gradient factor f_ij of each entry (grad W = f_ij x_ij, [1/m^5]) as the latest lambda or vorticity
    # pass found it, for the delta p or confinement pass after it: the CPU's passes only (neighbor_passes'
    # pair_factors), shape (0, 0) on CUDA.
    # A member here rather than a kernel argument: Warp's CPU build specialises a kernel for contiguous arrays only
    # while its arguments are one-dimensional, and without that lambda and delta p ran 7-10 % slower on the CPU
    factor: wp.array2d(dtype=float)
    # 1 where some entry of the slot's list is of another material, else 0: written by the first lambda pass of a
    # substep in the several-material passes without bodies (neighbor_passes' interface mark), and read
    # by the passes after it, which skip the per-pair material terms of a particle whose neighbours are all of its
    # own material
    mixed: wp.array(dtype=int)
    # each slot's material as one byte (sort_by_cell), which the several-material passes read of a neighbour
    # instead of Particles.material's four bytes (the interface mark's read of every list entry, Delta p's and
    # confinement's across an interface). Empty for one material. The same numbers bit for bit (five bundled scenes,
    # 4 frames, CPU and CUDA); one NVIDIA H200, 1M slab, `pbf-warp bench --device cuda --overhead --sizes 1M
    # --writers 8 --rounds 3 --frames 60` alternating four times with 09e1db9 (four-byte reads): the materials frame
    # 12.51-12.63 ms against 12.61-12.77 (+8.4 to +9.4 % against +9.0 to +10.1 %)
    material: wp.array(dtype=wp.uint8)


@wp.func
def neighbor_count(nb: Neighbors, s: int):
    return wp.min(nb.count[s], nb.index.shape[1])


@wp.func
def scorr_power(t: float, n: float):
    """t^n of s_corr (Eq. (13)): by multiplication where n is a whole number up to 8 (the paper's n = 4), which
    costs a few multiplies instead of wp.pow's logarithm and exponential; wp.pow otherwise. A while loop, not
    range() (see NEIGHBOR_LOOP): with range() the CPU's delta p pass took 9.0 ms instead of 8.1 (64k, one
    thread), the same numbers bit for bit."""
    k = int(n)
    if float(k) == n and k >= 0 and k <= 8:
        r = float(1.0)
        m = int(0)
        while m < k:
            r = r * t
            m += 1
        return r
    return wp.pow(t, n)


@wp.func
def xsph_across(p: Particles, mat_j: int, c_i: float, mi: float, mj: float):
    """The XSPH coefficient of a pair of two materials: the mean of their c, times 2 m_j / (m_i + m_j), so that the
    exchange keeps momentum."""
    return 0.5 * (c_i + p.viscosity[mat_j]) * (2.0 * mj / (mi + mj))


@wp.kernel
def predict_positions(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    dt: float,
    offset: int,
    # outputs
    x_pred: wp.array(dtype=wp.vec3),
):
    """Algorithm 1, lines 2-3: v <- v + dt f_ext, x* <- x + dt v (gravity and external accelerations [m/s^2])."""
    i = wp.tid() + offset
    vi = v[i] + gravity * dt
    x_pred[i] = x[i] + vi * dt


@wp.kernel
def sort_by_cell(
    point_id: wp.array(dtype=int),
    x_grid: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    lam_acc: wp.array(dtype=float),
    beta: float,
    mass: wp.array(dtype=float),
    material: wp.array(dtype=int),
    body: wp.array(dtype=int),
    offset: int,
    # outputs, in slot order (slot_of in particle order)
    slot_of: wp.array(dtype=int),
    x_pred_s: wp.array(dtype=wp.vec3),
    x_s: wp.array(dtype=wp.vec3),
    v_s: wp.array(dtype=wp.vec3),
    lam_s: wp.array(dtype=float),
    lam_mass_s: wp.array(dtype=float),
    mass_s: wp.array(dtype=float),
    material_s: wp.array(dtype=int),
    body_s: wp.array(dtype=int),
    material_byte_s: wp.array(dtype=wp.uint8),
):
    """Gather the per-particle data into the grid's cell order (slot s holds particle point_id[s]).

    x_grid is x*, on which the grid was built; x and v are the positions and velocities at the start of the
    substep, mass / material / body the particle's constants. lam_acc is the last substep's summed lambda,
    already averaged over the neighbourhood (compute_vorticity); beta times it is this substep's warm-start
    lambda (beta = 0 without a warm start). lam_mass_s, where it is not empty (several materials), receives that
    lambda times the particle's mass, which the several-material delta p reads (see compute_lambda's lam_mass).
    """
    s = wp.tid() + offset
    i = point_id[s]
    slot_of[i] = s
    x_pred_s[s] = x_grid[i]
    x_s[s] = x[i]
    v_s[s] = v[i]
    lam_i = beta * lam_acc[i]
    mi = mass[i]
    lam_s[s] = lam_i
    if lam_mass_s.shape[0] > 0:
        lam_mass_s[s] = lam_i * mi
    mass_s[s] = mi
    mat = material[i]
    material_s[s] = mat
    if material_byte_s.shape[0] > 0:
        material_byte_s[s] = wp.uint8(mat)
    body_s[s] = body[i]


@wp.func
def append_candidates(x_pred: wp.array(dtype=wp.vec3), xi: wp.vec3, s: int, first: int, last: int, h2: float,
                      branchless: int, n: int, index: wp.array2d(dtype=int)):
    """build_neighbors' inner loop: the slots first .. last - 1 within h of xi (slot s itself excluded) appended to
    row s of index, n of them so far; returns the new count (which goes on past the list's capacity)."""
    capacity = index.shape[1]
    t = first
    while t < last:  # not range(): see NEIGHBOR_LOOP
        d = xi - x_pred[t]
        inside = wp.dot(d, d) < h2 and t != s
        if branchless != 0:  # the CPU: write every candidate, count the ones inside
            if n < capacity:
                index[s, n] = t
            n += wp.where(inside, 1, 0)
        elif inside:
            if n < capacity:
                index[s, n] = t
            n += 1
        t += 1
    return n


# APPEND_NATIVE (the CPU's list build): append_candidates' loop, written in C++ over the raw pointers of the two
# contiguous arrays (x_pred, the lists) so that the compiler sees a fixed stride, instead of Warp's array accesses,
# which take each array's strides from memory: the same comparisons in the same order (the same lists, bit for bit),
# the build 38.5 -> 29.1 ms at 64k particles (one thread, the standard bench's state after 8 frames; a scratch probe,
# twelfth session; the traversal of the cells alone 7.8 ms); in the solver (benchmarks/overhead_phases.py --cpu-time,
# one thread) the list build and sort 23.4-24.9 -> 16.1-16.4 ms a substep. Blocks of 8 candidates, their distances
# first and then the appends, were no faster (28.8 ms), and a bit mask of each block's hits walked with
# count-trailing-zeros slower (41 ms: a branch a hit). On CUDA the Warp loop stays, with its branch (branchless 0):
# neighbor_build(False) gives the same PTX as the kernel before it (sm_90, wp.compile_aot_module, compared here).
_APPEND_NATIVE = r"""
const wp::vec3* x = (const wp::vec3*)x_pred.data;
int* row = (int*)((char*)index.data + (size_t)s * index.strides[0]);
const int capacity = index.shape[1];
const float xi0 = xi[0], xi1 = xi[1], xi2 = xi[2];
for (int t = first; t < last; ++t) {
    const float d0 = xi0 - x[t][0], d1 = xi1 - x[t][1], d2 = xi2 - x[t][2];
    const int inside = (d0 * d0 + d1 * d1 + d2 * d2 < h2) & (t != s);
    if (n < capacity) row[n] = t;
    n += inside;
}
return n;
"""


@wp.func_native(_APPEND_NATIVE)
def append_candidates_native(x_pred: wp.array(dtype=wp.vec3), xi: wp.vec3, s: int, first: int, last: int, h2: float,
                             branchless: int, n: int, index: wp.array2d(dtype=int)) -> int:
    """append_candidates for the CPU (APPEND_NATIVE): branchless always; x_pred and index must be contiguous."""
    ...


def neighbor_build(native: bool):
    """build_neighbors, with append_candidates' loop in Warp (native False: CUDA, and the reference) or in C++
    (native True: the CPU's, APPEND_NATIVE). Each is a module of its own (module="unique"), built with
    MODULE_OPTIONS."""
    append = append_candidates_native if native else append_candidates

    @wp.kernel(module="unique", module_options=MODULE_OPTIONS)
    def build_neighbors(
        g: CellGrid,
        x_pred: wp.array(dtype=wp.vec3),
        c: SolverConstants,
        branchless: int,
        offset: int,
        # outputs
        count: wp.array(dtype=int),
        index: wp.array2d(dtype=int),
    ):
        """Algorithm 1, line 6: the particles within h of x*_s, stored by slot as slots. x_pred is x* in slot order
        (sort_by_cell), and the cells around the particle's that come within h of it are visited slot range by slot
        range (kernels/grid.py), so the candidates are read from consecutive addresses. branchless = 1 writes every
        candidate at the list's end and advances it only past those within h, which a CPU runs without mispredicted
        branches (about one candidate in five is a neighbour); on a GPU the extra writes cost more than the branch.
        x_pred and index must be contiguous where native."""
        s = wp.tid() + offset
        xi = x_pred[s]
        n = int(0)
        # the cells that reach within h of x*_s: coordinates x0 .. x1 along each axis (on a wrapping axis not yet wrapped)
        x0 = cell_coord_of(g, xi[0] - c.h, 0)
        x1 = cell_coord_of(g, xi[0] + c.h, 0)
        for cz in range(cell_coord_of(g, xi[2] - c.h, 2), cell_coord_of(g, xi[2] + c.h, 2) + 1):
            z = cell_axis(g, cz, 2)
            gz = cell_gap(g, xi, cz, 2)
            for cy in range(cell_coord_of(g, xi[1] - c.h, 1), cell_coord_of(g, xi[1] + c.h, 1) + 1):
                y = cell_axis(g, cy, 1)
                gy = cell_gap(g, xi, cy, 1)
                gzy = gz * gz + gy * gy
                if gzy >= c.h2:  # the whole row of cells is farther than h
                    continue
                row = cell_index(g, 0, y, z)
                if g.wrap[0] != 0:  # the x axis wraps: the row's cells need not be consecutive, so one at a time
                    for cx in range(x0, x1 + 1):
                        gx = cell_gap(g, xi, cx, 0)
                        if gzy + gx * gx < c.h2:  # else the whole cell is farther than h
                            first, last = cell_slots(g, row + cell_axis(g, cx, 0))
                            n = append(x_pred, xi, s, first, last, c.h2, branchless, n, index)
                else:
                    # the row's cells within h are consecutive cell indices xa .. xb, so their slots are one range (keys
                    # are sorted): from the first occupied cell's first slot to the last occupied one's end
                    xa = x0
                    xb = x1
                    ga = cell_gap(g, xi, xa, 0)
                    while xa < xb and gzy + ga * ga >= c.h2:
                        xa += 1
                        ga = cell_gap(g, xi, xa, 0)
                    gb = cell_gap(g, xi, xb, 0)
                    while xb > xa and gzy + gb * gb >= c.h2:
                        xb -= 1
                        gb = cell_gap(g, xi, xb, 0)
                    first = int(0)
                    last = int(0)
                    for cx in range(xa, xb + 1):
                        f, e = cell_slots(g, row + cx)
                        if e > f:
                            first = f
                            break
                    for cx in range(xb, xa - 1, -1):
                        f, e = cell_slots(g, row + cx)
                        if e > f:
                            last = e
                            break
                    n = append(x_pred, xi, s, first, last, c.h2, branchless, n, index)
        count[s] = n

    return build_neighbors


build_neighbors = neighbor_build(False)
build_neighbors_native = neighbor_build(True)


@wp.kernel
def correct_gradient(
    nb: Neighbors,
    x_pred: wp.array(dtype=wp.vec3),
    p: Particles,
    boundary: Boundary,
    c: SolverConstants,
    offset: int,
    # outputs
    grad_corr: wp.array(dtype=wp.mat33),
):
    """The kernel gradient correction L_i = m M_i^-1 (Bonet & Lok 1999, "Variational and momentum preservation
    aspects of Smoothed Particle Hydrodynamic formulations", the corrected kernel gradient), relative to the rest
    lattice's m; compute_delta_and_collide uses it where Particles.corrected is set (scenes with rigid bodies).

    M_i = sum_j V (x_j - x_i) (x) grad_i W_ij (symmetric), with the walls' and colliders' share (boundary_moment),
    is the identity in the continuum: then the pressure pair sum of a linear pressure field is exactly its
    gradient. On particles it depends on their arrangement, and a lattice under pressure, sheared, reads a
    pressure force that resists the shear: a static shear stress proportional to the pressure, which a fluid
    does not have. It holds a slightly heavy body up in deep fluid (boba of 1150 kg/m^3 in tea stop some
    7 cm under the surface at every resolution). With L_i, sum_j V (x_j - x_i) (x) L_i grad_i W_ij = m I for any
    arrangement, so that stress is gone; on the rest lattice L_i = I. Where the neighbourhood is far from full
    (a free surface: det M_i < 0.7 m^3) or two surfaces overlap within h, L_i = I. Measured once per substep, on
    x* as the neighbour lists are.
    """
    i = wp.tid() + offset
    xi = x_pred[i]
    vol = p.mass[i] / p.rest_density[p.material[i]]  # V, the lattice's rest volume
    moment = wp.mat33(0.0)
    count_i = neighbor_count(nb, i)
    k = int(0)
    while k < count_i:  # not range(): see NEIGHBOR_LOOP
        j = nb.index[i, k]
        k += 1
        d = xi - x_pred[j]
        r2 = wp.dot(d, d)
        if r2 < c.h2:
            moment += wp.outer(-d, spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef) * vol)
    wall, near = boundary_moment(xi, boundary, c.h)
    moment = moment + wall
    m = c.moment
    out = wp.identity(n=3, dtype=float)
    if near < 2 and wp.determinant(moment) > 0.7 * m * m * m:
        out = wp.inverse(moment) * m
    grad_corr[i] = out


@wp.kernel
def chebyshev_combine(
    x: wp.array(dtype=wp.vec3),
    x_hat: wp.array(dtype=wp.vec3),
    omega: float,
    boundary: Boundary,
    c: SolverConstants,
    offset: int,
    # in: x_{k-1}; out: x_{k+1}
    x_prev: wp.array(dtype=wp.vec3),
):
    """Chebyshev semi-iterative acceleration of the Jacobi solve (Wang 2015, "A Chebyshev semi-iterative
    approach for accelerating projective and position-based dynamics", Eq. (12)):
    x_{k+1} = omega_{k+1} (x_hat_{k+1} - x_{k-1}) + x_{k-1}, x_hat the plain Jacobi iterate; then collisions.
    """
    i = wp.tid() + offset
    xp = x_prev[i]
    x_prev[i] = project_collisions(xp + (x_hat[i] - xp) * omega, x[i], boundary, c.radius)


@wp.kernel
def update_velocity(
    x: wp.array(dtype=wp.vec3),
    x_pred: wp.array(dtype=wp.vec3),
    v_in: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    boundary: Boundary,
    c: SolverConstants,
    offset: int,
    # outputs
    v_out: wp.array(dtype=wp.vec3),
):
    """Algorithm 1, line 21: v = (x* - x) / dt, then friction and restitution at the surfaces a particle touches."""
    i = wp.tid() + offset
    v = (x_pred[i] - x[i]) / c.dt
    v_arrive = v_in[i] + gravity * c.dt
    v_out[i] = boundary_velocity(x_pred[i], v, v_arrive, boundary, c.radius, c.contact_margin)


def neighbor_passes(multiphase: bool, pair_factors: bool = False, bodies: bool = False):
    """The four passes over the neighbour lists that depend on the particles' masses: compute_lambda,
    compute_delta_and_collide, compute_vorticity and apply_confinement_and_xsph, compiled for one material
    (multiphase False: every particle has the same mass and no body, and the terms between different masses are
    left out at compile time, which saves registers and instructions in every pass) or for several (Particles'
    masses and materials read per neighbour), and with bodies True also the rigid bodies' terms of delta p (the
    corrected kernel gradient L_i, nine floats held over the loop, and the push between two bodies' particles),
    which fluids of several densities alone do without. Returns them as a SimpleNamespace; pbf_warp.solver picks
    one by Model.multiphase, Model.body_count and the device. Each kernel is a module of its own (module="unique"),
    built with MODULE_OPTIONS.

    The interface mark (several materials without bodies; the namespace's interface_mark says whether the passes
    have it): the first lambda pass of a substep (first = 1) also marks in Neighbors.mixed each particle with an
    entry of another material in its list (within h or not), and the passes after it (lambda, delta p from a
    lambda pass, confinement) evaluate the per-pair terms between materials (lambda's mass ratio, the mean s_corr
    and XSPH coefficient, the material compare) only for marked particles: the others, all but those near an
    interface, skip them, which gives them the same numbers bit for bit (their neighbours' materials equal theirs).
    Delta p and vorticity read no neighbour's mass within one material (delta p reads it only for s_corr's mean
    across an interface and for the push between bodies): the several-material passes keep m lambda per particle
    (compute_lambda's lam_mass and lam_acc), and lambda writes V = m / rho for vorticity's V_j. With bodies every
    particle keeps them (two bodies of one material must still push each other apart). On the CPU (64.8k slab of
    `pbf-warp bench --overhead`, one thread) it took the oil-on-water substep from +9.4 to +5.3 % over bare water;
    on an H200 (1M slab) from 3.628 to 3.575 ms a substep (bare 3.084; the frame +21.7 -> +20.9 %): little there,
    where a warp's particles mostly share the mark, but not nothing (tests/test_cuda.py checks it on both).
    The first lambda pass costs more than the others (0.293 against 0.187 ms a launch, H200, 1M), but marking in
    the list build instead was slower each time it was tried: from a table of each cell's material (ninth
    session), from the cell grid (tenth), and (twelfth) inline for each accepted candidate, in a build kernel of
    its own for several materials (56 registers against the bare build's 48): the same mark, but the materials
    frame +12.2 / +11.9 % against +8.9 / +9.9 % for this pass's mark (one H200, 1M slab, alternating).

    INTERFACE_LOOP (apply_confinement_and_xsph, several materials without bodies): the pair loop is one material's,
    every pair taken as of the particle's own material, and a marked particle then runs a second loop over its list
    for the pairs across materials, which takes back what the first gave them (XSPH with its own c, cohesion) and
    adds their XSPH with the pair's mean coefficient. The first loop, without the terms between materials, needs
    fewer registers (48 against 64, CONFINEMENT_PASS_REGISTERS): on an H100 (1M slab) the pass took 0.302 ms a
    substep against 0.345. The same split of delta p's s_corr made it slower (1.098 against 1.055 ms a substep for
    its four passes): its loop needs no more registers for the terms between materials, and the second loop is
    extra work, so delta p keeps them in its loop. With bodies every particle would run both loops, so those passes
    keep the terms in the loop too. The sums differ from one loop's only in their rounding.

    pair_factors (the CPU's): compute_lambda and compute_vorticity keep each list entry's spiky gradient factor,
    grad W_ij = f_ij x_ij (kernels/sph.py spiky_factor), in Neighbors.factor, and the pass after each at the same
    positions (delta p, confinement) reads f_ij instead of taking a square root and a division per pair: the same
    numbers, bit for bit. On the CPU that takes delta p from 11.3 to 8.4 ms at 64k particles (one thread,
    benchmarks/pass_anatomy.py). On CUDA it is left out: the factors take another 4 bytes a list entry (256 B a
    particle, over the 512-byte budget), and there the passes wait on memory latency rather than on arithmetic.
    """
    variant = "bodies" if bodies else ("several" if multiphase else "one")
    solve_registers = SOLVE_PASS_REGISTERS[variant]
    confinement_registers = CONFINEMENT_PASS_REGISTERS[variant]
    flagged = multiphase and not bodies  # Neighbors.mixed is written and read (the interface mark, see above)
    # the boundary term: the CPU's passes (pair_factors) call its edge and collider terms only where they add
    # something (kernels/boundary.py BOUNDARY_CALLS)
    wall_density = boundary_density_gated if pair_factors else boundary_density

    @wp.kernel(module="unique", module_options=MODULE_OPTIONS, cuda_max_registers=solve_registers)
    def compute_lambda(
        nb: Neighbors,
        x_pred: wp.array(dtype=wp.vec3),
        p: Particles,
        boundary: Boundary,
        c: SolverConstants,
        first: int,
        offset: int,
        # outputs
        volume: wp.array(dtype=float),
        lam: wp.array(dtype=float),
        lam_acc: wp.array(dtype=float),
        wall_grad: wp.array(dtype=wp.vec3),
        lam_mass: wp.array(dtype=float),
    ):
        """Density (Eq. (2), poly6, plus the boundary term) and lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps) (Eq. (11)).

        C_i = rho_i / rho0_i - 1 (Eq. (1)) is clamped at zero, so the constraint only resists compression and a free
        surface does not pull particles together. grad_k C_i follows Eq. (8) with the mass m_k / rho0_i. Beside a
        particle of another mass, rho_i takes m_i W_ij (Solenthaler & Pajarola 2008, Eq. (5)), grad_j C_i = -V grad W_ij
        and its square is weighted by m_i / m_j (Macklin et al. 2014, Eq. (2), relative to m_i): see the header.

        volume_i = m_i / rho_i [m^3], the particle's volume at this density, is what compute_vorticity reads of each
        neighbour (V_j, no division per pair there). lam_acc sums the lambdas of the substep, warm pass included:
        on the first iteration (first = 1) lam still holds the warm-start lambda (gathered by sort_by_cell), which
        the sum starts from; compiled for several materials it sums m_i lambda_i instead [kg m^2], starting from
        lam_mass, where sort_by_cell left m_i times that warm-start lambda (so code that sets the warm start by hand
        sets both). Its neighbourhood average (compute_vorticity) is what the next substep's warm start reads.
        With pair_factors, nb.factor[i, k] receives f_ik of list entry k (0 beyond h), for the delta p pass.
        Compiled for several materials it also writes lam_mass_i = m_i lambda_i [kg m^2], which delta p reads of
        each neighbour instead of its mass and lambda (unused, and may be empty, for one material).
        """
        i = wp.tid() + offset
        xi = x_pred[i]
        mat_i = p.material[i]
        rho0 = p.rest_density[mat_i]
        mi = p.mass[i]
        rho = mi * c.poly6_zero
        vol = mi / rho0
        grad_i = wp.vec3(0.0)
        sum_grad2 = float(0.0)
        mixed_i = int(1)  # evaluate the terms between materials for this particle
        if wp.static(flagged):
            if first != 0:
                mixed_i = 0  # found below
            else:
                mixed_i = nb.mixed[i]
        count_i = neighbor_count(nb, i)
        k = int(0)
        while k < count_i:  # not range(): see NEIGHBOR_LOOP
            j = nb.index[i, k]
            k += 1
            if wp.static(flagged):
                if first != 0:  # every list entry, within h or not: a later pass may find it within h
                    if int(nb.material[j]) != mat_i:
                        mixed_i = 1
            d = xi - x_pred[j]
            r2 = wp.dot(d, d)
            if r2 < c.h2:
                rho += mi * poly6(r2, c.h2, c.poly6_coef)
                r = wp.sqrt(r2)
                g = spiky_grad(d, r, c.h, c.spiky_coef) * vol
                if wp.static(pair_factors):  # the same f_ij as spiky_grad's (the compiler computes it once)
                    nb.factor[i, k - 1] = spiky_factor(r, c.h, c.spiky_coef)
                grad_i += g
                g2 = wp.dot(g, g)
                if wp.static(multiphase):  # Solenthaler & Pajarola 2008, Eq. (5); Macklin et al. 2014, Eq. (2)
                    if mixed_i != 0:
                        mj = p.mass[j]
                        if mj != mi:  # most pairs are of one mass: they skip the division
                            g2 = g2 * (mi / mj)
                sum_grad2 += g2
            else:
                if wp.static(pair_factors):
                    nb.factor[i, k - 1] = 0.0
        if wp.static(flagged):
            if first != 0:
                nb.mixed[i] = mixed_i
        phi, gphi = wall_density(xi, boundary, c.h)
        rho += rho0 * phi
        grad_i += gphi
        constraint = wp.max(rho / rho0 - 1.0, 0.0)
        volume[i] = mi / rho
        lam_new = -constraint / (sum_grad2 + wp.dot(grad_i, grad_i) + c.relaxation)
        acc = lam_acc[i]
        if wp.static(multiphase):  # in mass units (m lambda): see compute_delta_and_collide and compute_vorticity
            if first != 0:
                acc = lam_mass[i]  # the warm-start lambda times m_i (sort_by_cell)
            lam_new_m = lam_new * mi
            lam_mass[i] = lam_new_m
            lam_acc[i] = acc + lam_new_m
        else:
            if first != 0:
                acc = lam[i]
            lam_acc[i] = acc + lam_new
        lam[i] = lam_new
        wall_grad[i] = gphi  # the boundary term's gradient at x*_i, which the delta p pass after this one reuses


    @wp.kernel(module="unique", module_options=MODULE_OPTIONS, cuda_max_registers=solve_registers)
    def compute_delta_and_collide(
        nb: Neighbors,
        x: wp.array(dtype=wp.vec3),
        x_pred: wp.array(dtype=wp.vec3),
        lam: wp.array(dtype=float),
        lam_mass: wp.array(dtype=float),
        wall_grad: wp.array(dtype=wp.vec3),
        p: Particles,
        boundary: Boundary,
        c: SolverConstants,
        scorr_scale: float,
        from_lambda: int,
        offset: int,
        # outputs
        x_out: wp.array(dtype=wp.vec3),
    ):
        """Delta p_i (Eq. (12)) with the artificial pressure s_corr (Eq. (13)), then collision response (Alg. 1, l. 14).

        Delta p_i = sum_j (m_j / rho0_i) (lambda_i + lambda_j + s_corr) grad W_ij + lambda_i grad phi_i, where the last
        term is the boundary's share (the wall does not move). s_corr = -k ((W_ij / W(dq))^n - (W(2r) / W(dq))^n)_+ :
        the rest lattice spacing's own value is subtracted, so a block at rest is in equilibrium while pairs closer
        than the rest spacing are still pushed apart (no clumping). The result is written to x_out (Jacobi); x, the
        position at the start of the substep, tells collisions which side a particle came from. scorr_scale is 1 in
        the iterations and 0 in the warm pass, which applies carried pressure only. from_lambda = 1 takes grad phi_i
        from wall_grad, where the iteration's lambda pass left it (at the same x*), instead of evaluating the walls and
        colliders again, and with pair_factors each pair's gradient factor from nb.factor (the warm pass, which no
        lambda pass precedes, passes 0).

        Between particles of different masses the correction is mass weighted (Macklin et al. 2014, Eq. (2)):
        Delta p_i = sum_j V (lambda_i + (m_j / m_i) lambda_j + 2 m_j / (m_i + m_j) s_corr) grad W_ij, which keeps
        sum_i m_i Delta p_i = 0; s_corr between two materials is the mean of theirs. With V = m_i / rho0_i this
        pass sums it as (1 / rho0_i) sum_j (m_i lambda_i + m_j lambda_j + 2 m_i m_j / (m_i + m_j) s_corr) grad W_ij,
        with m_j lambda_j read from lam_mass (compute_lambda, or sort_by_cell for the warm pass): the pair loop reads
        no mass and takes no branch on it, and only a pair closer than 2r across an interface reads the other's
        material and mass (for s_corr). For one material lam_mass is not read. Particles of two different rigid
        bodies closer than 2r are also pushed apart, in proportion to the other's mass (a contact constraint,
        Macklin et al. 2014, Sec. 5.1), so that bodies collide with each other as well as through the density.
        Where Particles.corrected is set (scenes with rigid bodies), grad W_ij in these pair terms is the
        corrected (L_i + L_j) / 2 grad W_ij of correct_gradient, still odd in i and j, so momentum is kept.
        """
        i = wp.tid() + offset
        xi = x_pred[i]
        mat_i = p.material[i]
        mi = p.mass[i]
        k_i = p.scorr_k[mat_i] * scorr_scale
        n_i = p.scorr_n[mat_i]
        inv_wq_i = p.scorr_inv_wq[mat_i]
        rest_i = p.scorr_rest[mat_i]
        body_i = p.body[i]
        contact = 2.0 * c.radius
        lam_pair = lam[i]  # the particle's own share of each pair term
        if wp.static(multiphase):  # the pair terms in mass units (see above)
            lam_pair = lam_mass[i]
            k_i = k_i * mi
        dp = wp.vec3(0.0)  # the pressure pair sum, without the factor scale
        dp_contact = wp.vec3(0.0)  # the bodies' contact pushes [m]
        L_i = wp.identity(n=3, dtype=float)
        if wp.static(bodies):
            if p.corrected != 0:
                L_i = p.grad_corr[i]
        mixed_i = int(1)  # evaluate the terms between materials for this particle
        if wp.static(flagged):
            if from_lambda != 0:  # the lambda pass before this one marked it (the warm pass has none before it)
                mixed_i = nb.mixed[i]
        count_i = neighbor_count(nb, i)
        k = int(0)
        while k < count_i:  # not range(): see NEIGHBOR_LOOP
            j = nb.index[i, k]
            k += 1
            d = xi - x_pred[j]
            r2 = wp.dot(d, d)
            if r2 < c.h2:
                # s_corr is nonzero only where W_ij > W(2r), i.e. closer than the rest spacing 2r, whatever the
                # material's k, n and dq: most pairs skip the power (and the warm pass, scorr_scale 0, all of them)
                s_corr = float(0.0)
                if r2 < c.contact2 and scorr_scale > 0.0:
                    w = poly6(r2, c.h2, c.poly6_coef)
                    s_corr = -k_i * wp.max(scorr_power(w * inv_wq_i, n_i) - rest_i, 0.0)
                    if wp.static(multiphase):
                        if mixed_i != 0:
                            mat_j = int(nb.material[j])
                            if mat_j != mat_i:  # the mean of the two materials' s_corr: the pair term stays symmetric
                                s_j = -p.scorr_k[mat_j] * scorr_scale * mi * wp.max(
                                    scorr_power(w * p.scorr_inv_wq[mat_j], p.scorr_n[mat_j]) - p.scorr_rest[mat_j], 0.0)
                                mj = p.mass[j]  # 0.5 (s_i + s_j) 2 m_i m_j / (m_i + m_j), with m_i in k_i already
                                s_corr = (s_corr + s_j) * (mj / (mi + mj))
                g = wp.vec3(0.0)
                if wp.static(pair_factors):
                    if from_lambda != 0:  # lambda's f_ij: no square root or division
                        g = d * nb.factor[i, k - 1]
                    else:
                        g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
                else:
                    g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
                if wp.static(multiphase):
                    if wp.static(bodies):
                        if p.corrected != 0:  # the corrected gradient (correct_gradient), symmetric in i and j
                            g = (L_i + p.grad_corr[j]) * g * 0.5
                    dp += g * (lam_pair + lam_mass[j] + s_corr)  # Macklin et al. 2014, Eq. (2), times m_i
                    if wp.static(bodies):
                        if body_i >= 0:
                            r = wp.sqrt(r2)
                            if r < contact and r > 0.0:
                                body_j = p.body[j]
                                if body_j >= 0 and body_j != body_i:  # contact between two bodies: keep 2r apart
                                    mj = p.mass[j]
                                    dp_contact += d * ((contact - r) / r * mj / (mi + mj))
                else:
                    dp += g * (lam_pair + lam[j] + s_corr)
        gphi = wp.vec3(0.0)
        if from_lambda != 0:  # the lambda pass just before this one measured it at the same x*_i
            gphi = wall_grad[i]
        else:
            phi, gphi_here = wall_density(xi, boundary, c.h)
            gphi = gphi_here
        # V, the pair sum's factor (1 / rho0_i in mass units), and lambda_i, read after the loop: not held over it
        scale = p.mass[i] / p.rest_density[mat_i]
        if wp.static(multiphase):
            scale = 1.0 / p.rest_density[mat_i]
        dp = dp * scale + dp_contact + gphi * lam[i]
        x_out[i] = project_collisions(xi + dp * c.over_relaxation, x[i], boundary, c.radius)


    @wp.kernel(module="unique", module_options=MODULE_OPTIONS, cuda_max_registers=VELOCITY_PASS_REGISTERS)
    def compute_vorticity(
        nb: Neighbors,
        x_pred: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        p: Particles,
        volume: wp.array(dtype=float),
        lam_acc: wp.array(dtype=float),
        boundary: Boundary,
        c: SolverConstants,
        offset: int,
        # outputs
        omega: wp.array(dtype=wp.vec3),
        density: wp.array(dtype=float),
        lam_avg: wp.array(dtype=float),
        omega_vol: wp.array(dtype=wp.vec3),
    ):
        """Vorticity omega_i = sum_j V_j (v_i - v_j) x grad_i W_ij (Eq. (15); equal to v_ij x grad_pj W, v_ij = v_j - v_i).

        V_j = m_j / rho_j uses the density of the last constraint pass (volume, written by compute_lambda). The same
        loop also measures the density at the corrected positions (Eq. (2) plus the boundary term), the one reported
        and used by later passes, and
        the warm start of the next substep: the poly6 (Shepard) average of the lambda summed over this substep,
        lam_avg_i = sum_j W_ij lam_acc_j / sum_j W_ij (the particle itself included).

        Carrying lambda from one substep to the next keeps the hydrostatic pressure instead of rebuilding it from
        compression every substep (as IISPH starts from half the previous pressure, Ihmsen et al. 2014). The
        average over the neighbourhood keeps the smooth (hydrostatic) part of the field, which it reproduces to
        first order in the interior, and drops the particle-scale part, which a fixed-count Jacobi solve leaves
        unconverged: fed back, that part is a delayed pressure that pumps energy into particle-scale jitter.
        What is averaged is the pressure-like m_j lambda_j (lambda is relative to the particle's mass, see the header),
        which is continuous across an interface between materials: compiled for several materials, lam_acc holds
        the sums in mass units (compute_lambda), and lam_avg_i = sum_j W_ij lam_acc_j / (m_i sum_j W_ij).
        It is taken here, at the end of the substep, rather than at the next substep's x*, so that it costs no pass
        of its own; the next substep's sort_by_cell gathers beta lam_avg as its warm-start lambda.

        omega_vol_i = (|omega_i|, m_i / rho_i, 0) with rho_i the density written here: what apply_confinement_and_xsph
        reads of each neighbour, so that it takes no square root or division per pair.
        """
        i = wp.tid() + offset
        xi = x_pred[i]
        vi = v[i]
        w = wp.vec3(0.0)
        mi = p.mass[i]
        rho = mi * c.poly6_zero
        num = c.poly6_zero * lam_acc[i]
        den = c.poly6_zero  # the particle itself is in the sum, so den > 0
        count_i = neighbor_count(nb, i)
        k = int(0)
        while k < count_i:  # not range(): see NEIGHBOR_LOOP
            j = nb.index[i, k]
            k += 1
            d = xi - x_pred[j]
            r2 = wp.dot(d, d)
            if r2 < c.h2:
                wij = poly6(r2, c.h2, c.poly6_coef)
                rho += mi * wij  # Solenthaler & Pajarola 2008, Eq. (5), as in compute_lambda
                num += wij * lam_acc[j]  # m_j lambda_j for several materials: no mass read here
                den += wij
                r = wp.sqrt(r2)
                g = spiky_grad(d, r, c.h, c.spiky_coef)
                if wp.static(pair_factors):  # for the confinement pass (the compiler computes f_ij once)
                    nb.factor[i, k - 1] = spiky_factor(r, c.h, c.spiky_coef)
                w += wp.cross(vi - v[j], g) * volume[j]
            else:
                if wp.static(pair_factors):
                    nb.factor[i, k - 1] = 0.0
        phi, gphi = wall_density(xi, boundary, c.h)
        rho_i = rho + p.rest_density[p.material[i]] * phi
        omega[i] = w
        density[i] = rho_i
        if wp.static(multiphase):
            lam_avg[i] = num / (den * mi)
        else:
            lam_avg[i] = num / den
        omega_vol[i] = wp.vec3(wp.length(w), mi / rho_i, 0.0)


    @wp.kernel(module="unique", module_options=MODULE_OPTIONS, cuda_max_registers=confinement_registers)
    def apply_confinement_and_xsph(
        nb: Neighbors,
        x_pred: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        omega: wp.array(dtype=wp.vec3),
        omega_vol: wp.array(dtype=wp.vec3),
        p: Particles,
        c: SolverConstants,
        offset: int,
        # outputs
        v_out: wp.array(dtype=wp.vec3),
        v_confined: wp.array(dtype=wp.vec3),
    ):
        """Vorticity confinement, XSPH viscosity and cohesion in one kernel over the neighbours, all three evaluated on
        the velocity v after the constraint solve (v_out = v + dt f + the XSPH and cohesion terms):

        * vorticity confinement (Eq. (16)): eta = grad |omega|, N = eta / |eta|, f = eps (N x omega), eps the
          material's coefficient [m/s], f an acceleration [m/s^2];
        * XSPH viscosity (Eq. (17)): c sum_j V_ij (v_j - v_i) W_ij, c the material's coefficient [-];
        * cohesion (Akinci et al. 2013, Eq. (1)): -dt kappa sum_j V_ij C(|x_ij|) x_ij / |x_ij| over neighbours of
          the same material, kappa the material's coefficient [m/s^2];

        V_ij = (V_i + V_j) / 2, the pair's mean volume (V = m / rho, rho of compute_vorticity): symmetric in i and
        j, so that both exchanges are equal and opposite within a pair (with V_j alone, a free block with XSPH on
        lost or gained momentum wherever its density varied, at its surface).

        With pair_factors, grad W_ij is the vorticity pass's f_ij x_ij (nb.factor), so this pass must follow it.

        The paper applies XSPH after confinement; taking both from the same v differs by c dt sum V (f_j - f_i) W,
        second order in dt, and saves a pass. Between two materials the pair's XSPH coefficient is the mean of their
        c, times 2 m_j / (m_i + m_j), so that the exchange keeps momentum (a rigid particle, c = 0, then takes its
        share of the drag of the fluid beside it). v_confined, when given (a non-empty array), receives v + dt f
        alone, for diagnostics (the validation's energy budget splits confinement from XSPH with it).

        Compiled for several materials without bodies, a particle of the interface mark runs a second loop over its
        list (INTERFACE_LOOP, see neighbor_passes): the first took every pair as of its own material, and the second
        takes back, for the pairs across materials, what the first added (XSPH with c_i, cohesion) and adds their
        XSPH with the pair's coefficient; a particle whose neighbours are all of the other material so keeps a
        cohesion of rounding size, not exactly 0.
        """
        i = wp.tid() + offset
        xi = x_pred[i]
        vi = v[i]
        wi = omega[i]
        wi_len = omega_vol[i][0]
        vol_i = omega_vol[i][1]
        mat_i = p.material[i]
        c_i = p.viscosity[mat_i]
        kappa = p.cohesion[mat_i]
        mi = p.mass[i]
        eta = wp.vec3(0.0)
        dv = wp.vec3(0.0)
        dv_pair = wp.vec3(0.0)
        acc = wp.vec3(0.0)
        mixed_i = int(1)  # run the second loop (INTERFACE_LOOP); read only where flagged
        if wp.static(flagged):
            mixed_i = nb.mixed[i]
        count_i = neighbor_count(nb, i)
        k = int(0)
        while k < count_i:  # not range(): see NEIGHBOR_LOOP
            j = nb.index[i, k]
            k += 1
            d = xi - x_pred[j]
            r2 = wp.dot(d, d)
            if r2 < c.h2:
                wv = omega_vol[j]  # |omega_j| and V_j = m_j / rho_j (compute_vorticity)
                vol = wv[1]
                g = wp.vec3(0.0)
                if wp.static(pair_factors):  # the vorticity pass's f_ij, at these positions
                    g = d * nb.factor[i, k - 1]
                else:
                    g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
                eta += g * ((wv[0] - wi_len) * vol)
                vol_ij = 0.5 * (vol + vol_i)  # symmetric in i and j, so the pair terms keep momentum
                vol_w = poly6(r2, c.h2, c.poly6_coef) * vol_ij
                same = True
                if wp.static(multiphase and not flagged):  # with bodies, here (flagged: INTERFACE_LOOP)
                    same = int(nb.material[j]) == mat_i
                if same:
                    dv += (v[j] - vi) * vol_w
                    if kappa > 0.0:
                        r = wp.sqrt(r2)
                        if r > 0.0:
                            acc -= d * (kappa * vol_ij * cohesion_spline(r, c.h, c.cohesion_coef) / r)
                else:
                    dv_pair += (v[j] - vi) * (vol_w * xsph_across(p, int(nb.material[j]), c_i, mi, p.mass[j]))
        if wp.static(flagged):
            if mixed_i != 0:  # INTERFACE_LOOP: the pairs across materials, which the loop took as i's own
                k = int(0)
                while k < count_i:
                    j = nb.index[i, k]
                    k += 1
                    mat_j = int(nb.material[j])
                    if mat_j != mat_i:
                        d = xi - x_pred[j]
                        r2 = wp.dot(d, d)
                        if r2 < c.h2:
                            vol_ij = 0.5 * (omega_vol[j][1] + vol_i)
                            vol_w = poly6(r2, c.h2, c.poly6_coef) * vol_ij
                            dv_j = v[j] - vi
                            dv -= dv_j * vol_w  # no XSPH of i's own c and no cohesion across: both taken back
                            if kappa > 0.0:
                                r = wp.sqrt(r2)
                                if r > 0.0:
                                    acc += d * (kappa * vol_ij * cohesion_spline(r, c.h, c.cohesion_coef) / r)
                            dv_pair += dv_j * (vol_w * xsph_across(p, mat_j, c_i, mi, p.mass[j]))
        f = wp.vec3(0.0)
        eta_len = wp.length(eta)
        if eta_len > 0.0:
            f = wp.cross(eta / eta_len, wi) * p.vorticity[mat_i]
        v_conf = vi + f * c.dt
        if v_confined.shape[0] > 0:
            v_confined[i] = v_conf
        out = v_conf + dv * c_i
        if wp.static(multiphase) or kappa > 0.0:
            out = out + dv_pair + acc * c.dt
        v_out[i] = out

    return SimpleNamespace(compute_lambda=compute_lambda, compute_delta_and_collide=compute_delta_and_collide,
                           compute_vorticity=compute_vorticity, apply_confinement_and_xsph=apply_confinement_and_xsph,
                           interface_mark=flagged)


ONE_MATERIAL = neighbor_passes(False)
SEVERAL_MATERIALS = neighbor_passes(True)  # several fluids, no rigid body
WITH_BODIES = neighbor_passes(True, bodies=True)
# the CPU's: lambda and vorticity keep each pair's gradient factor for the pass after them
ONE_MATERIAL_CPU = neighbor_passes(False, pair_factors=True)
SEVERAL_MATERIALS_CPU = neighbor_passes(True, pair_factors=True)
WITH_BODIES_CPU = neighbor_passes(True, pair_factors=True, bodies=True)


@wp.kernel
def commit(
    slot_of: wp.array(dtype=int),
    x_pred: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    lam_avg_s: wp.array(dtype=float),
    density_s: wp.array(dtype=float),
    offset: int,
    # outputs, in particle order
    x_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
    lam_acc: wp.array(dtype=float),
    density: wp.array(dtype=float),
):
    """Algorithm 1, line 23: x <- x*, with the final velocity; from slot order back to particle order, with the
    neighbourhood average of the summed lambda (compute_vorticity; the next substep's warm start reads it) and the
    density. A thread per particle gathers from its slot (slot_of, sort_by_cell), so the writes are consecutive."""
    i = wp.tid() + offset
    s = slot_of[i]
    x_out[i] = x_pred[s]
    v_out[i] = v[s]
    lam_acc[i] = lam_avg_s[s]
    density[i] = density_s[s]


@wp.kernel
def count_neighbors(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: float,
    # outputs
    count: wp.array(dtype=int),
):
    """Number of other points strictly closer than radius [m] to x[i] (tests and diagnostics)."""
    i = wp.tid()
    xi = x[i]
    n = int(0)
    r2max = radius * radius
    for j in wp.hash_grid_query(grid, xi, radius):
        if j != i:
            d = xi - x[j]
            if wp.dot(d, d) < r2max:
                n += 1
    count[i] = n
