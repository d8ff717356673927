# SPH smoothing kernels used by Position Based Fluids.
#
# Macklin & Müller 2013, "Position Based Fluids", Sec. 3: density is estimated with the poly6 kernel and
# constraint gradients with the spiky kernel's gradient (Müller et al. 2003, "Particle-Based Fluid Simulation
# for Interactive Applications", Eqs. (20) and (21)).
#
# The normalisation coefficients depend on the smoothing radius h only; they are computed once on the host
# (pbf_warp.sph.KernelCoefficients) and passed in, so no physical constant is written here.

import warp as wp


@wp.func
def poly6(r2: float, h2: float, coef: float):
    """Poly6 kernel W(r) = 315 / (64 pi h^9) (h^2 - r^2)^3 for r < h, else 0 (Müller 2003, Eq. 20).

    r2: squared distance [m^2]; h2: squared smoothing radius [m^2]; coef: 315 / (64 pi h^9) [1/m^9].
    Returns [1/m^3].
    """
    if r2 >= h2:
        return 0.0
    q = h2 - r2
    return coef * q * q * q


@wp.func
def spiky_factor(r: float, h: float, coef: float):
    """The spiky kernel's gradient divided by d (Müller 2003, Eq. 21): f(r) = -45 / (pi h^6) (h - r)^2 / r for
    0 < r < h, else 0, so that grad W(d) = f(|d|) d. r [m], coef = -45 / (pi h^6) [1/m^6]. Returns [1/m^5]."""
    if r >= h or r <= 0.0:
        return 0.0
    q = h - r
    return coef * q * q / r


@wp.func
def spiky_grad(d: wp.vec3, r: float, h: float, coef: float):
    """Gradient of the spiky kernel with respect to the first point (Müller 2003, Eq. 21).

    grad W(d) = -45 / (pi h^6) (h - r)^2 d / r for 0 < r < h, else 0; d = p_i - p_j [m], r = |d| [m],
    coef = -45 / (pi h^6) [1/m^6]. Returns [1/m^4]. It is odd in d: grad W(-d) = -grad W(d).
    """
    if r >= h or r <= 0.0:
        return wp.vec3(0.0)
    q = h - r
    # d * spiky_factor(r, h, coef), written out: as a call the CPU build's lambda pass was slower (14.1 against
    # 13.4 ms at 64k, one thread) and its results not bit for bit the same
    return d * (coef * q * q / r)


@wp.func
def cohesion_spline(r: float, h: float, coef: float):
    """Akinci et al. 2013 ("Versatile surface tension and adhesion for SPH fluids"), Eq. (2):
    C(r) = coef (h - r)^3 r^3 for h/2 < r <= h, coef (2 (h - r)^3 r^3 - h^6 / 64) for 0 < r <= h/2, else 0;
    coef = 32 / (pi h^9) [1/m^9]. Returns [1/m^3]; positive (attraction) beyond about 0.3 h, negative closer.
    """
    if r > h or r <= 0.0:
        return 0.0
    a = (h - r) * (h - r) * (h - r) * r * r * r
    h3 = h * h * h
    # both pieces, then a select: the rest spacing 2r is h / 2, so the nearest neighbours sit on either side of the
    # break at random, and a branch there is mispredicted half the time on the CPU
    return wp.where(2.0 * r > h, coef * a, coef * (2.0 * a - h3 * h3 / 64.0))
