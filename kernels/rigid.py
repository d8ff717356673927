# Rigid bodies as particle clusters kept rigid by shape matching.
#
# Müller, Heidelberger, Teschner & Gross 2005, "Meshless deformations based on shape matching" (ACM TOG 24(3)),
# Sec. 3.3: the rigid transform that best matches a body's particles x_i to its rest shape q_i (offsets from the
# rest centre of mass) is the centre of mass c of the x_i (Eq. (5)) and the rotation R of the polar decomposition
# of A_pq = sum_i m_i (x_i - c) q_i^T (Eq. (7)); the goal positions are g_i = R q_i + c (Eq. (8)), and with
# stiffness alpha = 1 the particles are moved onto them. The bodies' particles take part in the density solve
# (pbf_warp.kernels.pbf) like fluid particles, so fluid pushes bodies and bodies push fluid; matching after each
# iteration makes them rigid again, in the same iteration loop (Macklin et al. 2014, Sec. 6).
#
# Bodies are few: one thread per body loops over its contiguous range of particles (a gather, so no atomics and a
# fixed summation order: deterministic on every device). The ranges are in particle order; the solver's arrays
# are in slot order (pbf_warp.kernels.pbf, sort_by_cell), so a particle i is read and written at slot_of[i].
# Every particle of a body has the same mass, so the weights m_i cancel out of c and R.

import warp as wp

from .boundary import Boundary, project_collisions


@wp.struct
class Bodies:
    """The rigid bodies (pbf_warp.model.Model). Body b owns particles start[b] .. start[b] + count[b] - 1."""

    start: wp.array(dtype=int)
    count: wp.array(dtype=int)
    rest: wp.array(dtype=wp.vec3)  # q_i: rest offset [m] from the body's centre of mass, per particle


@wp.func
def rotation_of(a: wp.mat33):
    """The rotation of the polar decomposition A = R S (Müller et al. 2005, Eq. (7)), from the SVD A = U S V^T:
    R = U V^T, with the sign of U's last column flipped if that would be a reflection."""
    u = wp.mat33()
    sigma = wp.vec3()
    v = wp.mat33()
    wp.svd3(a, u, sigma, v)
    r = u * wp.transpose(v)
    if wp.determinant(r) < 0.0:
        u = wp.mat33(u[0, 0], u[0, 1], -u[0, 2], u[1, 0], u[1, 1], -u[1, 2], u[2, 0], u[2, 1], -u[2, 2])
        r = u * wp.transpose(v)
    return r


@wp.kernel
def match_bodies(
    bodies: Bodies,
    slot_of: wp.array(dtype=int),
    x_pred: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    boundary: Boundary,
    radius: float,
    offset: int,
    # outputs
    body_x: wp.array(dtype=wp.vec3),
    body_r: wp.array(dtype=wp.mat33),
):
    """One thread per body: centre of mass (Eq. (5)) and rotation (Eq. (7)) of its particles x* (slot order).

    The goal shape is then moved as a whole out of the walls and colliders: the per-axis extremes of what
    project_collisions asks of its particles (x, the positions at the start of the substep, tell it the side
    they came from), applied twice. So a body rests on the floor rigid and inside the domain.
    """
    b = wp.tid() + offset
    first = bodies.start[b]
    n = bodies.count[b]
    cm = wp.vec3(0.0)
    for k in range(n):
        cm += x_pred[slot_of[first + k]]
    cm = cm / float(n)
    a = wp.mat33(0.0)
    for k in range(n):
        a += wp.outer(x_pred[slot_of[first + k]] - cm, bodies.rest[first + k])
    r = rotation_of(a)
    for _ in range(2):
        lo = wp.vec3(0.0)
        hi = wp.vec3(0.0)
        for k in range(n):
            i = first + k
            g = cm + r * bodies.rest[i]
            d = project_collisions(g, x[slot_of[i]], boundary, radius) - g
            lo = wp.min(lo, d)
            hi = wp.max(hi, d)
        cm = cm + lo + hi
    body_x[b] = cm
    body_r[b] = r


@wp.kernel
def apply_goal_positions(
    particle_body: wp.array(dtype=int),
    slot_of: wp.array(dtype=int),
    rest: wp.array(dtype=wp.vec3),
    body_x: wp.array(dtype=wp.vec3),
    body_r: wp.array(dtype=wp.mat33),
    first: int,
    offset: int,
    # outputs
    x_pred: wp.array(dtype=wp.vec3),
):
    """x*_i <- g_i = R q_i + c (Müller et al. 2005, Eq. (8), stiffness 1), for the rigid particles from `first` on
    (particle order; x* in slot order)."""
    i = wp.tid() + offset + first
    b = particle_body[i]
    x_pred[slot_of[i]] = body_x[b] + body_r[b] * rest[i]


@wp.kernel
def body_orientations(
    body_r: wp.array(dtype=wp.mat33),
    offset: int,
    # outputs
    body_q: wp.array(dtype=wp.quat),
):
    """Each body's rotation as a unit quaternion (x, y, z, w), for export."""
    b = wp.tid() + offset
    body_q[b] = wp.quat_from_matrix(body_r[b])
