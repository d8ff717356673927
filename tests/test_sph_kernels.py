"""The SPH kernels and the rest lattice they define."""

import numpy as np
import warp as wp

from helpers import init_warp
from pbf_warp.kernels import boundary as KB
from pbf_warp.kernels.sph import poly6, spiky_grad
from pbf_warp.sph import KernelCoefficients, RestLattice, lattice_offsets, wall_tables

init_warp()

H = 0.016


@wp.kernel
def _eval(pts: wp.array(dtype=wp.vec3), h: float, c6: float, cs: float,
          w: wp.array(dtype=float), g: wp.array(dtype=wp.vec3), g_neg: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    d = pts[i]
    r = wp.length(d)
    w[i] = poly6(wp.dot(d, d), h * h, c6)
    g[i] = spiky_grad(d, r, h, cs)
    g_neg[i] = spiky_grad(-d, r, h, cs)


def _evaluate(points):
    k = KernelCoefficients(H)
    pts = wp.array(points.astype(np.float32), dtype=wp.vec3, device="cpu")
    n = len(points)
    w = wp.zeros(n, dtype=float, device="cpu")
    g = wp.zeros(n, dtype=wp.vec3, device="cpu")
    gn = wp.zeros(n, dtype=wp.vec3, device="cpu")
    wp.launch(_eval, n, [pts, H, k.poly6, k.spiky, w, g, gn], device="cpu")
    return w.numpy(), g.numpy(), gn.numpy()


def test_poly6_integrates_to_one():
    n = 96
    axis = (np.arange(n) + 0.5) / n * 2 * H - H  # midpoint rule over [-h, h]^3
    pts = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    w, _, _ = _evaluate(pts)
    integral = w.astype(np.float64).sum() * (2 * H / n) ** 3
    assert abs(integral - 1.0) < 2e-3


def test_kernels_vanish_at_and_beyond_h():
    pts = np.array([[H, 0, 0], [0, H, 0], [0.6 * H, 0.8 * H, 0], [2 * H, 0, 0]], dtype=np.float64)
    w, g, _ = _evaluate(pts)
    w0 = KernelCoefficients(H).poly6 * H**6
    assert np.all(w[[0, 1, 3]] == 0.0) and np.all(g[[0, 1, 3]] == 0.0)
    # (0.6 h, 0.8 h) is |d| = h up to float32 rounding of d
    assert w[2] < 1e-6 * w0 and np.linalg.norm(g[2]) < 1e-6 * abs(KernelCoefficients(H).spiky) * H**2


def test_spiky_gradient_is_antisymmetric_and_points_inward():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-H, H, size=(2000, 3))
    pts = pts[np.linalg.norm(pts, axis=1) < H]
    _, g, gn = _evaluate(pts)
    np.testing.assert_allclose(g, -gn, rtol=0, atol=1e-6 * np.abs(g).max())
    # grad W is anti-parallel to d: W decreases away from the centre
    assert np.all((g * pts).sum(1) < 0)


def test_rest_lattice_neighbours_and_volume():
    lat = RestLattice.measure(0.5 * H, H)
    # h = 4r = 2 spacings: 26 neighbours strictly inside h (6 more sit exactly on h with zero weight)
    assert lat.neighbors == 26
    assert len(lattice_offsets(0.5 * H, H)) == 27
    # volume is close to the lattice cell, spacing^3, but measured with the kernel
    assert 0.8 < lat.volume / (0.5 * H) ** 3 < 1.2


def test_wall_table_completes_the_lattice_at_the_first_layer():
    spacing = 0.5 * H
    lat = RestLattice.measure(spacing, H)
    phi, grad = wall_tables(spacing, H, lat.volume)
    d = np.linspace(0, H, len(phi))
    # a particle on the lattice's first layer (d = r) has its own half of the lattice plus the wall's
    off = lattice_offsets(spacing, H)
    own = off[off[:, 1] >= 0]  # neighbours on the fluid side of a wall below (y offsets >= 0)
    from pbf_warp.sph import poly6 as w6

    fluid_part = lat.volume * w6(np.linalg.norm(own, axis=1), H).sum()
    wall_part = np.interp(0.5 * spacing, d, phi)
    assert abs(fluid_part + wall_part - 1.0) < 1e-3
    assert phi[-1] == 0.0 and np.all(np.diff(phi) <= 1e-12)  # decays with distance
    assert np.all(grad <= 0.0)  # density rises toward the wall


@wp.kernel
def _boundary_both(x: wp.array(dtype=wp.vec3), b: KB.Boundary, h: float, phi: wp.array2d(dtype=float),
                   grad: wp.array2d(dtype=wp.vec3)):
    i = wp.tid()
    p0, g0 = KB.boundary_density(x[i], b, h)
    p1, g1 = KB.boundary_density_gated(x[i], b, h)
    phi[0, i] = p0
    grad[0, i] = g0
    phi[1, i] = p1
    grad[1, i] = g1


def test_gated_boundary_term_adds_every_term_bit_for_bit():
    # the CPU's passes call the boundary term's edge and collider parts only where they can add something
    # (kernels/boundary.py BOUNDARY_CALLS): at points inside, outside, on the walls, along the edges and in the corners
    # of boxes as wide as 10 h and narrower than 2 h, with 0, 1 and 3 colliders, both forms give the same bits
    rng = np.random.default_rng(3)
    h = 0.1
    for upper in [(1.0, 1.0, 1.0), (0.15, 1.0, 0.5), (1.0, 0.05, 1.0)]:
        hi = np.array(upper)
        for colliders in (0, 1, 3):
            b = KB.Boundary()
            d = KB.Domain()
            d.lower, d.upper, d.friction, d.restitution = wp.vec3(0.0), wp.vec3(*upper), 0.1, 0.0
            b.domain = d
            b.wall_phi, b.wall_grad, b.wall_moment_n, b.wall_moment_t = (
                wp.array(rng.normal(size=65).astype(np.float32), dtype=float, device="cpu") for _ in range(4))
            b.edge_phi, b.edge_grad = (
                wp.array(rng.normal(size=(33, 33)).astype(np.float32), dtype=float, device="cpu") for _ in range(2))
            cs = []
            for k in range(colliders):
                c = KB.Collider()
                c.shape = KB.COLLIDER_SPHERE if k % 2 else KB.COLLIDER_BOX
                a = rng.uniform(0.1, 0.6, 3) * hi
                c.a, c.b, c.radius = wp.vec3(*a), wp.vec3(*(a + rng.uniform(0.05, 0.3, 3) * hi)), 0.1
                c.friction = c.restitution = 0.0
                cs.append(c)
            b.colliders = wp.array(cs, dtype=KB.Collider, device="cpu") if cs else wp.empty(0, dtype=KB.Collider,
                                                                                                device="cpu")
            n = 20000
            x = rng.uniform(-0.2, 1.2, (n, 3)) * hi
            near = np.where(rng.random((n // 2, 3)) < 0.5, rng.uniform(-1.5 * h, 1.5 * h, (n // 2, 3)),
                            hi - rng.uniform(-1.5 * h, 1.5 * h, (n // 2, 3)))
            x[: n // 2] = near  # by the walls, edges and corners, inside and out
            x[:500] = np.round(x[:500] / h) * h  # at whole multiples of h from a wall
            phi = wp.zeros((2, n), dtype=float, device="cpu")
            grad = wp.zeros((2, n), dtype=wp.vec3, device="cpu")
            wp.launch(_boundary_both, n, [wp.array(x.astype(np.float32), dtype=wp.vec3, device="cpu"), b, h],
                      [phi, grad], device="cpu")
            p, g = phi.numpy(), grad.numpy()
            assert (p[0] != 0.0).sum() > n // 4  # the walls were at work
            np.testing.assert_array_equal(p[0].view(np.uint32), p[1].view(np.uint32))
            np.testing.assert_array_equal(g[0].view(np.uint32), g[1].view(np.uint32))
