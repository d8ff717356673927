# Boundaries: the domain box and static colliders (boxes and spheres).
#
# Two things come from a boundary:
#  * a density contribution, so that a particle next to a wall does not read a low density and the fluid does
#    not pack against the floor. It is an analytic wall term: the wall is treated locally as a plane, and the
#    missing neighbours behind it are a half-space continuing the rest lattice (spacing 2r, first fluid layer at
#    distance r). Its normalised density phi(d) = V sum_b W and the normal component of V sum_b grad W are
#    tabulated over the distance d in [0, h] on the host (pbf_warp.sph.wall_tables) and read here. This plays
#    the role of the boundary particles of Akinci et al. 2012 ("Versatile rigid-fluid coupling for
#    incompressible SPH", Eq. (4)) without sampling the walls.
#  * collision projection inside the solver iterations (Macklin & Müller 2013, Algorithm 1, line 14) and a
#    velocity response with Coulomb friction and restitution after the velocity update.
#
# BOUNDARY_CALLS: the container's edge terms and the colliders' loop are functions of their own. The CPU's neighbour
# passes take boundary_density_gated, which calls them only where they can add something (a particle within h of two
# walls; a scene with colliders): with the loops inline, boundary_density was too large for the CPU build to inline
# into its passes, and each call then copied the Boundary struct (a few hundred bytes): at 64k particles (one thread,
# benchmarks/pass_anatomy.py) the boundary term alone took 2.26 ms a pass, gated 0.40 ms, and lambda 13.4 -> 11.7
# ms. CUDA's passes call both every time, as the loops inline did: gated, lambda took 4.5 % longer there (H100, 1M,
# benchmarks/overhead_phases.py, 0.80-0.81 against 0.76-0.78 ms a substep). The numbers are the same bit for bit
# either way (each function continues the sums it is handed, in the same order).

import warp as wp

COLLIDER_BOX = wp.constant(0)
COLLIDER_SPHERE = wp.constant(1)


@wp.struct
class Collider:
    """A static solid inside the domain.

    shape: COLLIDER_BOX or COLLIDER_SPHERE.
    a: box lower corner, or sphere centre [m]. b: box upper corner [m] (unused for spheres).
    radius: sphere radius [m]. friction: Coulomb coefficient [-]. restitution: normal restitution [0, 1].
    """

    shape: int
    a: wp.vec3
    b: wp.vec3
    radius: float
    friction: float
    restitution: float


@wp.struct
class Domain:
    """The container: an axis-aligned box [m] that particle centres never leave (kept r inside it)."""

    lower: wp.vec3
    upper: wp.vec3
    friction: float
    restitution: float


@wp.struct
class Boundary:
    """Everything a particle meets: the container, the colliders, and the wall tables over d in [0, h]."""

    domain: Domain
    colliders: wp.array(dtype=Collider)
    wall_phi: wp.array(dtype=float)  # phi(d) [-]
    wall_grad: wp.array(dtype=float)  # d phi / dn (d) [1/m]
    edge_phi: wp.array2d(dtype=float)  # psi(d1, d2) [-], counted by both walls of an edge
    edge_grad: wp.array2d(dtype=float)  # d psi / dn1 (d1, d2) [1/m]
    wall_moment_n: wp.array(dtype=float)  # a(d): the wall's share of the gradient moment, normal part [-]
    wall_moment_t: wp.array(dtype=float)  # b(d): the same, each tangential axis [-]


@wp.func
def wall_lookup(table: wp.array(dtype=float), d: float, h: float):
    """Linear interpolation in a table sampled at d = 0 .. h; zero at and beyond h."""
    if d >= h:
        return 0.0
    n = table.shape[0]
    s = wp.max(d, 0.0) / h * float(n - 1)
    k = wp.min(int(s), n - 2)
    t = s - float(k)
    return table[k] * (1.0 - t) + table[k + 1] * t


@wp.func
def edge_lookup(table: wp.array2d(dtype=float), d1: float, d2: float, h: float):
    """Bilinear interpolation in a table sampled on [0, h]^2; zero when either distance reaches h."""
    if d1 >= h or d2 >= h:
        return 0.0
    n = table.shape[0]
    s1 = wp.max(d1, 0.0) / h * float(n - 1)
    s2 = wp.max(d2, 0.0) / h * float(n - 1)
    k1 = wp.min(int(s1), n - 2)
    k2 = wp.min(int(s2), n - 2)
    t1 = s1 - float(k1)
    t2 = s2 - float(k2)
    a = table[k1, k2] * (1.0 - t2) + table[k1, k2 + 1] * t2
    b = table[k1 + 1, k2] * (1.0 - t2) + table[k1 + 1, k2 + 1] * t2
    return a * (1.0 - t1) + b * t1


@wp.func
def wall_distance(x: wp.vec3, domain: Domain, axis: int, side: int):
    """Distance [m] from x to the domain wall on `axis` (side 0: lower, 1: upper) and the sign of its inward normal."""
    if side == 0:
        return x[axis] - domain.lower[axis], 1.0
    return domain.upper[axis] - x[axis], -1.0


@wp.func
def collider_distance(c: Collider, x: wp.vec3):
    """Signed distance [m] from x to the collider's surface (negative inside) and the outward unit normal."""
    if c.shape == COLLIDER_SPHERE:
        d = x - c.a
        r = wp.length(d)
        n = wp.vec3(0.0, 1.0, 0.0)
        if r > 0.0:
            n = d / r
        return r - c.radius, n
    # box: exact signed distance (Quilez), normal from the closest face or the outside offset
    center = 0.5 * (c.a + c.b)
    half = 0.5 * (c.b - c.a)
    p = x - center
    q = wp.vec3(wp.abs(p[0]) - half[0], wp.abs(p[1]) - half[1], wp.abs(p[2]) - half[2])
    outside = wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))
    lo = wp.length(outside)
    if lo > 0.0:
        n = wp.vec3(wp.sign(p[0]) * outside[0], wp.sign(p[1]) * outside[1], wp.sign(p[2]) * outside[2]) / lo
        return lo, n
    # inside: the face of least penetration
    axis = int(0)
    qm = q[0]
    if q[1] > qm:
        axis = 1
        qm = q[1]
    if q[2] > qm:
        axis = 2
        qm = q[2]
    n = wp.vec3(0.0)
    n[axis] = wp.sign(p[axis])
    if n[axis] == 0.0:
        n[axis] = 1.0
    return qm, n


@wp.func
def edges_density(x: wp.vec3, domain: Domain, edge_phi: wp.array2d(dtype=float), edge_grad: wp.array2d(dtype=float),
                  h: float, phi_in: float, grad_in: wp.vec3):
    """boundary_density's edge terms: phi_in and grad_in less each edge's quarter-space, which both of its walls
    counted (inclusion-exclusion)."""
    phi = phi_in
    grad = grad_in
    for a1 in range(2):
        for a2 in range(a1 + 1, 3):
            for s1 in range(2):
                d1, n1 = wall_distance(x, domain, a1, s1)
                if d1 < h:
                    for s2 in range(2):
                        d2, n2 = wall_distance(x, domain, a2, s2)
                        if d2 < h:
                            phi -= edge_lookup(edge_phi, d1, d2, h)
                            grad[a1] = grad[a1] - n1 * edge_lookup(edge_grad, d1, d2, h)
                            grad[a2] = grad[a2] - n2 * edge_lookup(edge_grad, d2, d1, h)
    return phi, grad


@wp.func
def colliders_density(x: wp.vec3, colliders: wp.array(dtype=Collider), phi_table: wp.array(dtype=float),
                      grad_table: wp.array(dtype=float), h: float, phi_in: float, grad_in: wp.vec3):
    """boundary_density's collider terms: phi_in and grad_in plus each collider's half-space within h."""
    phi = phi_in
    grad = grad_in
    for c in range(colliders.shape[0]):
        d, n = collider_distance(colliders[c], x)
        if d < h:
            phi += wall_lookup(phi_table, d, h)
            grad += n * wall_lookup(grad_table, d, h)
    return phi, grad


def boundary_density_function(gated: bool):
    """boundary_density, built with the edge and collider terms called only where they can add something (gated:
    the CPU's passes) or everywhere (see BOUNDARY_CALLS)."""

    @wp.func
    def boundary_density(x: wp.vec3, b: Boundary, h: float):
        """Normalised density phi [-] and its gradient [1/m] that the walls and colliders add at x.

        Near an edge of the container the two walls' half-spaces overlap behind both; that quarter-space is
        subtracted once (pbf_warp.sph.edge_tables), so an edge particle of the rest lattice reads rho0.

        phi is V sum_b W(x - x_b) over the virtual half-space lattice behind each boundary within h, so that
        rho_i = sum_j m_j W_ij + rho0_i phi (Akinci et al. 2012, Eq. (4), with an analytic wall).
        """
        domain = b.domain
        phi = float(0.0)
        grad = wp.vec3(0.0)
        near = int(0)  # walls within h
        for axis in range(3):
            # lower wall, inward normal +e_axis
            d = x[axis] - domain.lower[axis]
            if d < h:
                phi += wall_lookup(b.wall_phi, d, h)
                grad[axis] = grad[axis] + wall_lookup(b.wall_grad, d, h)
                near += 1
            # upper wall, inward normal -e_axis
            d = domain.upper[axis] - x[axis]
            if d < h:
                phi += wall_lookup(b.wall_phi, d, h)
                grad[axis] = grad[axis] - wall_lookup(b.wall_grad, d, h)
                near += 1
        if wp.static(gated):
            if near >= 2:  # an edge needs two walls within h
                phi, grad = edges_density(x, domain, b.edge_phi, b.edge_grad, h, phi, grad)
            if b.colliders.shape[0] > 0:
                phi, grad = colliders_density(x, b.colliders, b.wall_phi, b.wall_grad, h, phi, grad)
        else:
            phi, grad = edges_density(x, domain, b.edge_phi, b.edge_grad, h, phi, grad)
            phi, grad = colliders_density(x, b.colliders, b.wall_phi, b.wall_grad, h, phi, grad)
        return phi, grad

    return boundary_density


boundary_density = boundary_density_function(False)
boundary_density_gated = boundary_density_function(True)  # the CPU's passes (BOUNDARY_CALLS)


@wp.func
def boundary_moment(x: wp.vec3, b: Boundary, h: float):
    """The walls' and colliders' share [-] of the gradient moment sum_b V (x_b - x_i) (x) grad_i W_ib at x, over
    the same virtual half-space lattices as boundary_density (pbf_warp.sph.wall_moment_tables): a(d) n n^T +
    b(d) (I - n n^T) per surface within h. Also returns how many surfaces lie within h: where two or more do,
    their half-spaces overlap and the sum is not exact (the caller leaves the gradient uncorrected there)."""
    domain = b.domain
    m = wp.mat33(0.0)
    near = int(0)
    for axis in range(3):
        for side in range(2):
            d, sgn = wall_distance(x, domain, axis, side)
            if d < h:
                a = wall_lookup(b.wall_moment_n, d, h)
                t = wall_lookup(b.wall_moment_t, d, h)
                for k in range(3):
                    if k == axis:
                        m[k, k] = m[k, k] + a
                    else:
                        m[k, k] = m[k, k] + t
                near += 1
    for c in range(b.colliders.shape[0]):
        d, n = collider_distance(b.colliders[c], x)
        if d < h:
            a = wall_lookup(b.wall_moment_n, d, h)
            t = wall_lookup(b.wall_moment_t, d, h)
            m += wp.outer(n, n) * (a - t) + wp.identity(n=3, dtype=float) * t
            near += 1
    return m, near


@wp.func
def collider_push(c: Collider, x: wp.vec3, x_prev: wp.vec3, radius: float, lo: wp.vec3, hi: wp.vec3):
    """Where x must move so that it keeps a distance r [m] from the collider, given where the particle came from.

    A fast particle can cross most of a thin solid in one substep, and the nearest face from x is then the wrong
    one. So when x_prev lay outside the grown solid, the face (box) or side (sphere) it came from is used. A box
    face whose exit lies outside lo..hi (the range particle centres may occupy in the domain: a face resting on
    the floor, say) is never used.
    """
    if c.shape == COLLIDER_SPHERE:
        d = x - c.a
        dist = wp.length(d)
        reach = c.radius + radius
        if dist >= reach:
            return x
        d_prev = x_prev - c.a
        n = wp.vec3(0.0, 1.0, 0.0)
        if wp.dot(d, d_prev) < 0.0 and wp.length(d_prev) >= reach:
            n = wp.normalize(d_prev)  # went past the centre: leave on the side it entered
        elif dist > 0.0:
            n = d / dist
        return c.a + n * reach
    center = 0.5 * (c.a + c.b)
    half = 0.5 * (c.b - c.a) + wp.vec3(radius)
    p = x - center
    q = wp.vec3(wp.abs(p[0]) - half[0], wp.abs(p[1]) - half[1], wp.abs(p[2]) - half[2])
    if q[0] >= 0.0 or q[1] >= 0.0 or q[2] >= 0.0:
        return x
    pp = x_prev - center
    qp = wp.vec3(wp.abs(pp[0]) - half[0], wp.abs(pp[1]) - half[1], wp.abs(pp[2]) - half[2])
    # preferred exit: the face the particle came in through, when it came from outside
    pref_axis = int(-1)
    pref_sign = float(1.0)
    if qp[0] >= 0.0 or qp[1] >= 0.0 or qp[2] >= 0.0:
        pref_axis = 0
        if qp[1] > qp[pref_axis]:
            pref_axis = 1
        if qp[2] > qp[pref_axis]:
            pref_axis = 2
        if pp[pref_axis] < 0.0:
            pref_sign = -1.0
    # otherwise the face of least penetration; faces flush with a domain wall are no exit
    best_axis = int(-1)
    best_sign = float(1.0)
    best_move = float(1.0e30)
    for a in range(3):
        for k in range(2):
            sgn = float(2 * k - 1)
            exit_at = center[a] + sgn * half[a]
            if exit_at >= lo[a] and exit_at <= hi[a]:
                move = half[a] - sgn * p[a]
                if a == pref_axis and sgn == pref_sign:
                    move = -1.0  # always wins when it is a valid exit
                if move < best_move:
                    best_move = move
                    best_axis = a
                    best_sign = sgn
    out = x
    if best_axis >= 0:
        out[best_axis] = center[best_axis] + best_sign * half[best_axis]
    return out


@wp.func
def project_collisions(x: wp.vec3, x_prev: wp.vec3, b: Boundary, radius: float):
    """Move x out of every collider and then into the domain box, keeping a distance r [m] from each surface.

    x_prev is the particle's position at the start of the substep. The domain clamp is per axis and comes last,
    so walls, edges and corners all hold: after it, every coordinate lies in [lower + r, upper - r].
    """
    lo = b.domain.lower + wp.vec3(radius)
    hi = b.domain.upper - wp.vec3(radius)
    p = x
    for c in range(b.colliders.shape[0]):
        p = collider_push(b.colliders[c], p, x_prev, radius, lo, hi)
    return wp.vec3(
        wp.clamp(p[0], lo[0], hi[0]),
        wp.clamp(p[1], lo[1], hi[1]),
        wp.clamp(p[2], lo[2], hi[2]),
    )


@wp.func
def contact_response(v: wp.vec3, v_in: wp.vec3, n: wp.vec3, friction: float, restitution: float):
    """Velocity after contact with a surface of outward normal n.

    v: velocity after the position solve [m/s]; v_in: velocity the particle brought into the contact [m/s].
    The normal part bounces back at restitution * (incoming normal speed); Coulomb friction removes up to
    friction * (normal velocity change) from the tangential part, never reversing it.
    """
    vn_in = wp.dot(v_in, n)
    if vn_in >= 0.0:
        return v
    vn = wp.dot(v, n)
    vn_new = wp.max(vn, -restitution * vn_in)
    vt = v - n * vn
    vt_len = wp.length(vt)
    dvn = vn_new - vn_in
    if vt_len > 0.0:
        vt = vt * (wp.max(vt_len - friction * dvn, 0.0) / vt_len)
    return vt + n * vn_new


@wp.func
def boundary_velocity(x: wp.vec3, v: wp.vec3, v_in: wp.vec3, b: Boundary, radius: float, contact_margin: float):
    """Apply friction and restitution for every surface that x touches (within r + margin [m])."""
    domain = b.domain
    out = v
    touch = radius + contact_margin
    for axis in range(3):
        if x[axis] - domain.lower[axis] <= touch:
            n = wp.vec3(0.0)
            n[axis] = 1.0
            out = contact_response(out, v_in, n, domain.friction, domain.restitution)
        if domain.upper[axis] - x[axis] <= touch:
            n = wp.vec3(0.0)
            n[axis] = -1.0
            out = contact_response(out, v_in, n, domain.friction, domain.restitution)
    for c in range(b.colliders.shape[0]):
        col = b.colliders[c]
        d, n = collider_distance(col, x)
        if d <= touch:
            out = contact_response(out, v_in, n, col.friction, col.restitution)
    return out
