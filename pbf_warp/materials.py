"""Materials: the physical constants of a particle's substance, in SI units, and their display colours."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

FLUID = "fluid"
RIGID = "rigid"
COLOR_MATERIAL = "material"
COLOR_VELOCITY = "velocity"

# the seed's velocity scheme (the same ramp as kernels/render.py: speed_color): slow deep blue, azure, fast near-white
_SPEED_RAMP = np.array([(0.02, 0.12, 0.50), (0.05, 0.45, 0.95), (0.80, 0.95, 1.00)], dtype=np.float32)
VELOCITY_ALPHA_MIN = 0.25  # opacity of the fastest particles in the velocity scheme (as RenderSettings.alpha_min)


@dataclass(frozen=True)
class Material:
    """One substance.

    kind: "fluid" (takes part in the density solve as liquid) or "rigid" (particles of a rigid body, kept rigid
        by shape matching; they take part in the density solve too, which couples them with the fluid).
    density: rest density rho0 [kg/m^3]. Every particle has the rest volume V of the lattice, so its mass is
        rho0 V: a lighter material has lighter particles, and buoyancy follows from the mass-weighted solve.
    viscosity: XSPH coefficient c [-] (Macklin & Müller 2013, Eq. (17)); the fraction of the velocity
        difference to the neighbourhood average removed per substep. 0 disables it.
    vorticity: vorticity-confinement coefficient epsilon [m/s] (Eq. (16)); f = epsilon (N x omega) is an
        acceleration [m/s^2] because omega is [1/s]. 0 disables it.
    cohesion: surface-tension coefficient kappa [m/s^2] (the cohesion term of Akinci et al. 2013, "Versatile
        surface tension and adhesion for SPH fluids", Eq. (1), per unit mass and with the pair's mean volume
        V_ij = (V_i + V_j) / 2 in place of the neighbour's mass, so that the pair forces are equal and opposite):
        a_i = -kappa sum_j V_ij C(|x_ij|) x_ij / |x_ij| over neighbours of the same material, C their spline
        [1/m^3]. 0 disables it.
    surface_tension: sigma [N/m], the physical alternative to cohesion: when set, kappa is derived from it at the
        scene's smoothing radius h (cohesion_for_surface_tension), so the same sigma holds at every resolution.
        Cohesion acts between particles of the same material, so sigma is the material's tension against
        whatever is not itself: the air, or an immiscible fluid beside it. None: kappa is `cohesion`.
        viscosity, vorticity and cohesion act on fluids only: a rigid material's are not used (a fluid beside a
        body takes half its own XSPH coefficient for the pair).
    scorr_k, scorr_n, scorr_dq: the artificial pressure s_corr of Eq. (13) for this material: strength k [-],
        exponent n [-], dq as a fraction of h [-]; None takes simulation.scorr_k / scorr_n / scorr_dq.
    color: display colour, linear RGB in [0, 1].
    color_scheme: "material" (the colour) or "velocity" (the seed's scheme: slow deep blue to fast near-white,
        faster particles more transparent, down to 0.25 times the opacity at speed_max).
    opacity: display opacity in [0, 1] [-] (1: opaque); a render composites a translucent material over what is
        behind it, e.g. pearls inside a milk tea. Display only: the simulation does not use it.
    speed_max: the speed [m/s] at the fast end of the velocity scheme; None: sqrt(2 g H), H the domain's height.
    """

    name: str
    kind: str = FLUID
    density: float = 1000.0
    viscosity: float = 0.01
    vorticity: float = 0.01
    cohesion: float = 0.0
    surface_tension: float | None = None
    scorr_k: float | None = None
    scorr_n: float | None = None
    scorr_dq: float | None = None
    color: tuple[float, float, float] = field(default=(0.2, 0.45, 0.9))
    color_scheme: str = COLOR_MATERIAL
    speed_max: float | None = None
    opacity: float = 1.0

    @property
    def is_rigid(self) -> bool:
        return self.kind == RIGID


BUILTIN_MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        # water at 20 C: 998 kg/m^3, rounded
        Material("water", FLUID, density=1000.0, viscosity=0.01, vorticity=0.01, color=(0.2, 0.45, 0.9)),
        # vegetable oil: ~910 kg/m^3 and some 60 times water's dynamic viscosity; XSPH c five times water's.
        # Oil and water do not mix: their interfacial tension (0.02-0.03 N/m; oil against air ~0.032 N/m) holds a
        # body of oil together, which PBF's density constraint, resisting only compression, does not do
        Material("oil", FLUID, density=900.0, viscosity=0.05, vorticity=0.005, surface_tension=0.03,
                 color=(0.85, 0.7, 0.2)),
        # milk tea: water with milk solids and sugar, ~1030 kg/m^3, a little thicker than water. No artificial
        # pressure s_corr (scorr_k = 0, the simulation's default is 0.1): it is not a physical term, and in the tea it
        # was what held a pearl back. Every pair that a body moving through the tea shears closer than the rest
        # spacing is pushed apart by it, a drag like a viscosity of some 2 Pa s (a pearl of 15 mm radius, 1150 kg/m^3,
        # fell at 2.5 cm/s instead of the ~0.3 m/s of Newton drag in water-thin tea; benchmarks/boba_sinking.py
        # tube=1, r = 3 mm: 0.14 m/s at 0.5 s without it). The tea at rest stays calm without it (boba_tea's cup
        # without pearls, r = 3 mm, at 2 s: RMS speed 6.4 mm/s against 4.8 with it, the same densest particle)
        Material("milk_tea", FLUID, density=1030.0, viscosity=0.02, vorticity=0.01, scorr_k=0.0,
                 color=(0.78, 0.62, 0.45)),
        # expanded polystyrene beads: 30-50 kg/m^3
        Material("styrofoam", RIGID, density=40.0, viscosity=0.0, vorticity=0.0, color=(0.95, 0.95, 0.95)),
        # tapioca pearls, cooked: ~1150 kg/m^3, so they sink in tea; coloured by speed, as the seed drew them. No
        # s_corr (scorr_k = 0; a pair of two materials takes the mean of theirs): a body's particles are kept at their
        # spacing by shape matching and cannot clump, and between a pearl and the fluid s_corr was a drag on it too
        Material("boba", RIGID, density=1150.0, viscosity=0.0, vorticity=0.0, scorr_k=0.0, color=(0.12, 0.07, 0.05),
                 color_scheme=COLOR_VELOCITY),
    )
}


def builtin_material(name: str, **changes) -> Material:
    """A copy of a built-in material with some fields changed."""
    return replace(BUILTIN_MATERIALS[name], **changes)


# sigma = SURFACE_TENSION_PER_COHESION rho0 kappa h^2 for Akinci et al. 2013's cohesion spline C (kernels/sph.py).
# The spline is a pair force F(r) = m_i kappa V_ij C(r) (V_ij = V inside the medium) between particles of number
# density n = 1/V, i.e. a pair potential phi(r) = -rho0 V^2 kappa int_r^h C. The tension of a flat surface of such
# a medium (half the work per unit area of parting two half-spaces; Kirkwood & Buff 1949, continuum form) is
#   sigma = -(pi n^2 / 2) int_0^h r^3 phi(r) dr = (pi rho0 kappa / 8) int_0^h r^4 C(r) dr   (by parts)
# and with C's coefficient 32 / (pi h^9) the integral is exactly (21 / 28160) (32 / pi) h^2.
SURFACE_TENSION_PER_COHESION = 21.0 / 7040.0  # [-]


def cohesion_for_surface_tension(sigma: float, density: float, h: float) -> float:
    """The cohesion kappa [m/s^2] that gives a surface tension sigma [N/m] to a fluid of rest density [kg/m^3]
    at smoothing radius h [m]: kappa = sigma / (SURFACE_TENSION_PER_COHESION rho0 h^2)."""
    return sigma / (SURFACE_TENSION_PER_COHESION * density * h * h)


def material_cohesion(m: Material, h: float) -> float:
    """kappa [m/s^2] of a material at smoothing radius h [m]: from its surface_tension when set, else its cohesion."""
    if m.surface_tension is not None:
        return cohesion_for_surface_tension(m.surface_tension, m.density, h)
    return m.cohesion


def speed_colors(speed: np.ndarray, speed_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The velocity scheme for speeds [m/s]: colours (N, 3) and opacities (N,), float32."""
    s = np.clip(np.asarray(speed, dtype=np.float32) / np.float32(speed_max), 0.0, 1.0)
    t = np.clip(2.0 * s, 0.0, 1.0)[:, None]
    u = np.clip(2.0 * s - 1.0, 0.0, 1.0)[:, None]
    rgb = np.where(s[:, None] < 0.5, _SPEED_RAMP[0] + (_SPEED_RAMP[1] - _SPEED_RAMP[0]) * t,
                   _SPEED_RAMP[1] + (_SPEED_RAMP[2] - _SPEED_RAMP[1]) * u)
    alpha = 1.0 - (1.0 - VELOCITY_ALPHA_MIN) * s
    return rgb.astype(np.float32), alpha.astype(np.float32)


def default_speed_max(gravity, lower, upper) -> float:
    """sqrt(2 g H) [m/s]: the speed of a fall through the domain's height H [m] under |gravity| [m/s^2]."""
    g = math.sqrt(sum(c * c for c in gravity)) or 9.81
    return math.sqrt(2.0 * g * max(upper[1] - lower[1], 1e-9))
