# The uniform cell grid of the neighbour search: particles sorted by cell, and each cell's range of slots.
#
# The domain is cut into cubic cells of the smoothing radius h, counted from the domain's lower corner; an axis of
# more than dims cells (the grid holds at most pbf_warp.solver.HASH_GRID_MAX_DIM cells an axis) wraps around, as a
# hash grid does, and positions outside the domain are clamped into its first or last cell on the other axes.
# Building it (pbf_warp.solver.CellGrid.build): cell_keys gives every particle its cell index, a radix sort of
# (cell, particle) pairs puts the particles in cell order (slot s holds particle point_id[s], the "slots" of
# kernels/pbf.py), and cell_ranges marks where each occupied cell's slots start and end. The tables are cleared
# before that, every build (start = end = 0: an empty cell), so a lookup reads the two words alone; trusting a
# stale table instead, by checking that the slot it names lies in the cell (key[start] == cell), cost a dependent
# load at every cell visited.
#
# A query then visits the cells that reach within the radius of a point (27 with cells of h), skipping those that lie
# farther (a quarter of them on average, the corners and edges away from the point), and reads their slots, which
# lie together in memory: the particles' data is sorted into slot order (kernels/pbf.py sort_by_cell), so a cell's
# particles are read from consecutive addresses, with no gather through particle indices; and since cells along x
# have consecutive indices, a row of them is one range of slots, read in one loop. (Green 2008, "Particle
# Simulation using CUDA", and most GPU SPH codes since, sort particles by cell for the same reason.)

import warp as wp


@wp.struct
class CellGrid:
    """Cells of size cell [m] an axis (inv_cell = 1 / cell) from lower [m]; dims cells an axis, wrap = 1 on axes that
    wrap around.
    count: the particles (slots) in the grid; key[s]: the cell of slot s, ascending; point_id[s]: its particle;
    start[c], end[c]: the first slot of cell c and one past its last; both 0 for an empty cell (CellGrid.build in
    pbf_warp.solver clears them before cell_ranges fills in the occupied cells)."""

    lower: wp.vec3
    cell: wp.vec3
    inv_cell: wp.vec3
    dims: wp.vec3i
    wrap: wp.vec3i
    count: int
    key: wp.array(dtype=int)
    point_id: wp.array(dtype=int)
    start: wp.array(dtype=int)
    end: wp.array(dtype=int)


@wp.func
def cell_axis(g: CellGrid, c: int, axis: int):
    """Cell coordinate c along axis brought into the grid: wrapped on a wrapping axis, else -1 when outside."""
    d = g.dims[axis]
    if g.wrap[axis] != 0:
        return ((c % d) + d) % d
    if c < 0 or c >= d:
        return -1
    return c


@wp.func
def cell_coord_of(g: CellGrid, u: float, axis: int):
    """The cell coordinate along axis of a point whose coordinate there is u [m], where the cell lies in space: on
    an axis that does not wrap, clamped into the grid; on one that wraps, not yet wrapped (cell_axis wraps it)."""
    c = int(wp.floor((u - g.lower[axis]) * g.inv_cell[axis]))
    if g.wrap[axis] != 0:
        return c
    return wp.clamp(c, 0, g.dims[axis] - 1)


@wp.func
def cell_coord(g: CellGrid, x: wp.vec3, axis: int):
    """cell_coord_of x's coordinate along axis."""
    return cell_coord_of(g, x[axis], axis)


@wp.func
def cell_gap(g: CellGrid, x: wp.vec3, c: int, axis: int):
    """Distance [m] along axis from x to the slab of cells with coordinate c (zero inside it). On an axis that does
    not wrap, the first and the last slab reach out to infinity: they hold the points clamped into them."""
    lo = g.lower[axis] + float(c) * g.cell[axis]
    gap = float(0.0)
    if g.wrap[axis] != 0 or c > 0:
        gap = wp.max(gap, lo - x[axis])
    if g.wrap[axis] != 0 or c < g.dims[axis] - 1:
        gap = wp.max(gap, x[axis] - (lo + g.cell[axis]))
    return gap


@wp.func
def cell_index(g: CellGrid, cx: int, cy: int, cz: int):
    return (cz * g.dims[1] + cy) * g.dims[0] + cx


@wp.func
def cell_slots(g: CellGrid, c: int):
    """The slots of cell c, first and one past the last; (0, 0) when the cell is empty."""
    return g.start[c], g.end[c]


@wp.kernel
def cell_keys(
    g: CellGrid,
    x: wp.array(dtype=wp.vec3),
    offset: int,
    # outputs: the sort's input pairs
    key: wp.array(dtype=int),
    point_id: wp.array(dtype=int),
):
    """Each particle's cell index, paired with the particle, for the sort."""
    i = wp.tid() + offset
    xi = x[i]
    key[i] = cell_index(g, cell_axis(g, cell_coord(g, xi, 0), 0), cell_axis(g, cell_coord(g, xi, 1), 1),
                        cell_axis(g, cell_coord(g, xi, 2), 2))
    point_id[i] = i


@wp.kernel
def cell_ranges(
    g: CellGrid,
    offset: int,
    # outputs
    start: wp.array(dtype=int),
    end: wp.array(dtype=int),
):
    """Where each occupied cell's slots start and end, from the sorted keys."""
    s = wp.tid() + offset
    k = g.key[s]
    if s == 0:
        start[k] = s
    elif g.key[s - 1] != k:
        start[k] = s
    if s == g.count - 1:
        end[k] = s + 1
    elif g.key[s + 1] != k:
        end[k] = s + 1
