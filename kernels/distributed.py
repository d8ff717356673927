# Data movement of a distributed run (pbf_warp.distributed): no physics, so no equation to cite.
#
# A rank holds its own particles in local indices [0, owned) and copies of other ranks' particles near its slab
# (ghosts) in [owned, owned + ghosts). Between the passes of a substep the ghosts' predicted positions x* are
# refreshed from their owners: the owner packs the x* of the particles it lends into one contiguous buffer
# (gather_vec3), the buffers go through MPI, and the borrower writes them over its ghosts (scatter_vec3).
#
# The solver's scratch arrays may be stored in another order than the particles (hash-grid slot order):
# slot_of[i] is where particle i's entry is, the identity when the solver keeps particle order.

import warp as wp


@wp.kernel
def gather_vec3(
    src: wp.array(dtype=wp.vec3),
    index: wp.array(dtype=int),
    slot_of: wp.array(dtype=int),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    """out[k] = src[slot_of[index[k]]]: the values [m] of the particles listed in index, packed."""
    k = wp.tid()
    out[k] = src[slot_of[index[k]]]


@wp.kernel
def scatter_vec3(
    values: wp.array(dtype=wp.vec3),
    first: int,
    slot_of: wp.array(dtype=int),
    # outputs
    dst: wp.array(dtype=wp.vec3),
):
    """dst[slot_of[first + k]] = values[k]: packed values [m] written over the particles first, first + 1, ..."""
    k = wp.tid()
    dst[slot_of[first + k]] = values[k]
