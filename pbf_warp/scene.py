"""Scene files: loading, strict validation and overrides.

A scene is a TOML file (SI units, Y up; the keys are listed in DESIGN.md and README.md). Every key is checked
when the scene is loaded; anything wrong raises :class:`SceneError` with the file and the dotted key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from .materials import BUILTIN_MATERIALS, COLOR_MATERIAL, COLOR_VELOCITY, FLUID, RIGID, Material


class SceneError(ValueError):
    """A scene that cannot be used; the message names the file and the key."""


# ----------------------------------------------------------------------------------------------------------
# parameter objects


# the depth number g D dt^2 / r^2 [-] below which 4 iterations hold water at rest, with a margin under the measured
# edge (3.4-3.6; SimulationParams.depth_number_limit)
DEPTH_NUMBER_AT_4 = 3.2


@dataclass(frozen=True)
class SimulationParams:
    """Time stepping and the PBF solver.

    fps: frames per second [1/s]. frames: default frame count of ``run``. substeps: substeps per frame, the fewest
    a frame takes (see cfl).
    iterations: density-constraint iterations per substep (fixed, no early exit). gravity [m/s^2].
    relaxation: epsilon of Eq. (11) relative to the rest lattice's sum |grad C|^2 [-].
    scorr_k, scorr_n, scorr_dq: artificial pressure of Eq. (13): strength k [-], exponent n [-] and the
    reference distance dq as a fraction of h [-].
    over_relaxation: factor omega on each Jacobi correction delta p [-], in (0, 2). On the rest lattice the
    Jacobi iteration matrix of PBF (poly6 density, spiky gradient) has eigenvalues up to 2.74 times its
    diagonal, so plain Jacobi converges only for omega < 2 / 2.74 = 0.73.
    chebyshev_rho: spectral radius estimate rho [0, 1) of the Chebyshev semi-iterative acceleration of the
    Jacobi solve (Wang 2015); 0 turns it off.
    warm_start: fraction beta [0, 1) of the previous substep's summed lambda (averaged over the neighbourhood)
    applied in a warm pass before the iterations, so that hydrostatic pressure is carried between substeps
    instead of being rebuilt from compression.
    cfl: the farthest the fastest particle may move in one substep, as a fraction of h [-]. A frame whose
    particles could move farther takes more substeps than ``substeps`` (see Simulator: the count is chosen
    from the previous frame's largest speed). max_substeps: the most substeps a frame may take (default
    max(64, substeps)). max_speed: speeds are clamped to this after every substep [m/s]; None: no clamp.
    max_depth_number: the largest depth number g D dt^2 / r^2 [-] a substep may have, D the depth of the scene's
    particles along gravity at the start (their extent, plus r at either end) [m], dt the substep [s], r the
    particle radius [m]: a frame takes at least the substeps that keep it there (see Simulator). A fixed number
    of Jacobi iterations holds a column of water at rest only while the depth number stays under a limit; above
    it the corrections at the floor grow from substep to substep and the column blows apart. None: the measured
    limit with a margin for this many iterations, depth_number_limit; 0: no depth rule.
    """

    fps: int = 60
    frames: int = 120
    substeps: int = 4
    iterations: int = 4
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    relaxation: float = 0.01
    scorr_k: float = 0.1
    scorr_n: float = 4.0
    scorr_dq: float = 0.2
    over_relaxation: float = 0.7
    chebyshev_rho: float = 0.87
    warm_start: float = 0.6
    cfl: float = 0.4
    max_substeps: int | None = None
    max_speed: float | None = None
    max_depth_number: float | None = None

    @property
    def depth_number_limit(self) -> float:
        """max_depth_number, default DEPTH_NUMBER_AT_4 (iterations / 4)^0.7: benchmarks/deep_column.py's columns
        at rest (r = 2, 4 and 8 mm; 4, 6 and 8 substeps a frame) held up to a depth number of 3.4 and blew apart from
        3.6 at 4 iterations, held to 4.8 and blew apart from 5.5 at 6, and held to 5.5 and blew apart from 6.8 at 8."""
        if self.max_depth_number is not None:
            return self.max_depth_number
        return DEPTH_NUMBER_AT_4 * (self.iterations / 4.0) ** 0.7

    @property
    def substep_limit(self) -> int:
        """The most substeps a frame may take: max_substeps, default max(64, substeps)."""
        return self.max_substeps if self.max_substeps is not None else max(64, self.substeps)


@dataclass(frozen=True)
class DomainParams:
    """The container box [m]; friction [-] and restitution [0, 1] of its walls."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    friction: float = 0.0
    restitution: float = 0.0


@dataclass(frozen=True)
class ParticleParams:
    """radius r [m] (lattice spacing 2r); smoothing_radius h [m], default 4r."""

    radius: float
    smoothing_radius: float | None = None

    @property
    def spacing(self) -> float:
        return 2.0 * self.radius

    @property
    def h(self) -> float:
        return self.smoothing_radius if self.smoothing_radius is not None else 4.0 * self.radius


@dataclass(frozen=True)
class FluidBlock:
    """Fluid particles on the rest lattice filling a box (lower, upper [m]) or a sphere (center [m], radius [m]).

    velocity: initial velocity [m/s]. A box's bounds are kept as lower/upper for both shapes (a sphere's
    bounding box), so overlap and containment checks treat both alike.
    """

    material: str
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shape: str = "box"
    center: tuple[float, float, float] | None = None
    radius: float | None = None


@dataclass(frozen=True)
class RigidBlock:
    """A rigid body of particles on the rest lattice filling a box (lower, upper [m]) or a sphere (center [m],
    radius [m]), kept rigid by shape matching. velocity: initial velocity [m/s]; angular_velocity [rad/s] about
    the body's centre of mass. As for FluidBlock, lower/upper are kept for both shapes (a sphere's bounding box).
    """

    material: str
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shape: str = "box"
    center: tuple[float, float, float] | None = None
    radius: float | None = None

    def contains(self, points, margin: float):
        """Which of the points [m], shape (N, 3), lie inside the body's shape grown by margin [m]."""
        import numpy as np

        points = np.asarray(points, dtype=np.float64)
        if self.shape == "sphere":
            return np.linalg.norm(points - np.array(self.center), axis=1) < self.radius + margin
        return np.all((points > np.array(self.lower) - margin) & (points < np.array(self.upper) + margin), axis=1)


@dataclass(frozen=True)
class ColliderSpec:
    """A static solid: a box (lower, upper [m]) or a sphere (center [m], radius [m])."""

    shape: str
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    center: tuple[float, float, float] | None = None
    radius: float | None = None
    friction: float = 0.0
    restitution: float = 0.0

    def contains(self, points, margin: float):
        """Which of the points [m], shape (N, 3), lie inside the solid grown by margin [m]."""
        import numpy as np

        points = np.asarray(points, dtype=np.float64)
        if self.shape == "sphere":
            return np.linalg.norm(points - np.array(self.center), axis=1) < self.radius + margin
        lo = np.array(self.lower) - margin
        hi = np.array(self.upper) + margin
        return np.all((points > lo) & (points < hi), axis=1)


@dataclass(frozen=True)
class CameraParams:
    """The preview camera: position and target [m], world up direction, vertical field of view fov [degrees]."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0


@dataclass(frozen=True)
class Scene:
    """A validated scene."""

    name: str
    description: str
    source: str
    simulation: SimulationParams
    domain: DomainParams
    particles: ParticleParams
    fluids: tuple[FluidBlock, ...]
    colliders: tuple[ColliderSpec, ...] = ()
    materials: dict[str, Material] = field(default_factory=dict)
    camera: CameraParams | None = None
    rigids: tuple[RigidBlock, ...] = ()
    raw: dict | None = field(default=None, compare=False, repr=False)  # the validated table (checkpoints)

    def replace_simulation(self, **changes) -> "Scene":
        """This scene with some simulation parameters changed (its table ``raw`` follows)."""
        import copy
        from dataclasses import replace

        raw = copy.deepcopy(self.raw) if self.raw is not None else None
        if raw is not None:
            sim = raw.setdefault("simulation", {})
            for k, v in changes.items():
                if v is None:
                    sim.pop(k, None)
                else:
                    sim[k] = list(v) if isinstance(v, tuple) else v
        return replace(self, simulation=replace(self.simulation, **changes), raw=raw)


# ----------------------------------------------------------------------------------------------------------
# validation helpers


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise SceneError(f"{self.source}: {key}: {message}")

    def table(self, raw: Any, key: str) -> dict:
        if not isinstance(raw, dict):
            self.fail(key, f"expected a table, got {_type_name(raw)}")
        return raw

    def known(self, raw: dict, prefix: str, allowed: set[str]):
        for k in raw:
            if k not in allowed:
                hint = _closest(k, allowed)
                self.fail(f"{prefix}{k}", "unknown key" + (f" (did you mean '{prefix}{hint}'?)" if hint else ""))

    def number(self, raw: dict, prefix: str, key: str, default=None, *, integer=False, check=None, what=""):
        full = prefix + key
        if key not in raw:
            if default is _REQUIRED:
                self.fail(full, "missing required key")
            return default
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
            self.fail(full, f"expected {'an integer' if integer else 'a number'}, got {_type_name(value)} {value!r}")
        if not integer:
            value = _as_float(value)
            if not math.isfinite(value):
                self.fail(full, f"must be finite, got {value!r}")
        if check is not None and not check(value):
            self.fail(full, f"must be {what}, got {value!r}")
        return value

    def vec3(self, raw: dict, prefix: str, key: str, default=None):
        full = prefix + key
        if key not in raw:
            if default is _REQUIRED:
                self.fail(full, "missing required key")
            return default
        value = raw[key]
        if (
            not isinstance(value, list)
            or len(value) != 3
            or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in value)
        ):
            self.fail(full, f"expected a list of 3 numbers, got {value!r}")
        if not all(math.isfinite(_as_float(c)) for c in value):
            self.fail(full, f"must be finite, got {value!r}")
        return tuple(float(c) for c in value)

    def string(self, raw: dict, prefix: str, key: str, default=None, choices=None):
        full = prefix + key
        if key not in raw:
            if default is _REQUIRED:
                self.fail(full, "missing required key")
            return default
        value = raw[key]
        if not isinstance(value, str):
            self.fail(full, f"expected a string, got {_type_name(value)} {value!r}")
        if choices is not None and value not in choices:
            self.fail(full, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        return value

    def box(self, lower, upper, key: str):
        if any(lo >= hi for lo, hi in zip(lower, upper)):
            self.fail(key, f"lower {list(lower)} must be below upper {list(upper)} on every axis")


_REQUIRED = object()


def _as_float(value) -> float:
    """float(value), with an integer too large for a float (TOML integers are unbounded in tomllib) as inf."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table"}.get(
        type(v), type(v).__name__
    )


def _closest(word: str, options: set[str]) -> str | None:
    import difflib

    m = difflib.get_close_matches(word, sorted(options), n=1, cutoff=0.6)
    return m[0] if m else None


_positive = (lambda v: v > 0, "positive")
_non_negative = (lambda v: v >= 0, "non-negative")
_unit = (lambda v: 0 <= v <= 1, "in [0, 1]")
_at_least_one = (lambda v: v >= 1, "at least 1")
MAX_SUBSTEPS = 10_000
_substep_range = (lambda v: 1 <= v <= MAX_SUBSTEPS, f"in [1, {MAX_SUBSTEPS}]")


def _num(c: _Checker, raw, prefix, key, default, rule=None, integer=False):
    check, what = rule if rule else (None, "")
    return c.number(raw, prefix, key, default, integer=integer, check=check, what=what)


# ----------------------------------------------------------------------------------------------------------
# sections


def _parse_simulation(c: _Checker, raw: dict) -> SimulationParams:
    p = "simulation."
    d = SimulationParams()
    c.known(raw, p, set(SimulationParams.__dataclass_fields__))
    substeps = _num(c, raw, p, "substeps", d.substeps, _substep_range, integer=True)
    return SimulationParams(
        fps=_num(c, raw, p, "fps", d.fps, (lambda v: 0 < v <= 100_000, "in [1, 100000]"), integer=True),
        frames=_num(c, raw, p, "frames", d.frames, (lambda v: 0 <= v < 2**31, "in [0, 2^31)"), integer=True),
        substeps=substeps,
        iterations=_num(c, raw, p, "iterations", d.iterations, (lambda v: 1 <= v <= 1000, "in [1, 1000]"),
                        integer=True),
        gravity=c.vec3(raw, p, "gravity", d.gravity),
        relaxation=_num(c, raw, p, "relaxation", d.relaxation, _positive),
        scorr_k=_num(c, raw, p, "scorr_k", d.scorr_k, _non_negative),
        scorr_n=_num(c, raw, p, "scorr_n", d.scorr_n, _positive),
        scorr_dq=_num(c, raw, p, "scorr_dq", d.scorr_dq, (lambda v: 0 < v < 1, "in (0, 1)")),
        warm_start=_num(c, raw, p, "warm_start", d.warm_start, (lambda v: 0 <= v < 1, "in [0, 1)")),
        over_relaxation=_num(c, raw, p, "over_relaxation", d.over_relaxation, (lambda v: 0 < v < 2, "in (0, 2)")),
        chebyshev_rho=_num(c, raw, p, "chebyshev_rho", d.chebyshev_rho, (lambda v: 0 <= v < 1, "in [0, 1)")),
        cfl=_num(c, raw, p, "cfl", d.cfl, (lambda v: 0 < v <= 1, "in (0, 1]")),
        max_substeps=_num(c, raw, p, "max_substeps", None, (lambda v: substeps <= v <= MAX_SUBSTEPS,
                          f"in [simulation.substeps, {MAX_SUBSTEPS}] = [{substeps}, {MAX_SUBSTEPS}]"), integer=True),
        max_speed=_num(c, raw, p, "max_speed", None, _positive),
        max_depth_number=_num(c, raw, p, "max_depth_number", None, _non_negative),
    )


def _parse_domain(c: _Checker, raw: dict) -> DomainParams:
    p = "domain."
    c.known(raw, p, {"lower", "upper", "friction", "restitution"})
    lower = c.vec3(raw, p, "lower", _REQUIRED)
    upper = c.vec3(raw, p, "upper", _REQUIRED)
    c.box(lower, upper, "domain")
    return DomainParams(
        lower=lower,
        upper=upper,
        friction=_num(c, raw, p, "friction", 0.0, _non_negative),
        restitution=_num(c, raw, p, "restitution", 0.0, _unit),
    )


def _parse_particles(c: _Checker, raw: dict) -> ParticleParams:
    p = "particles."
    c.known(raw, p, {"radius", "smoothing_radius"})
    radius = _num(c, raw, p, "radius", _REQUIRED, _positive)
    h = _num(c, raw, p, "smoothing_radius", None, _positive)
    if h is not None and not (2.0 * radius < h <= 8.0 * radius):
        c.fail(p + "smoothing_radius", f"must lie in (2 r, 8 r] = ({2 * radius}, {8 * radius}], got {h}")
    return ParticleParams(radius=radius, smoothing_radius=h)


_MATERIAL_KEYS = {"kind", "density", "viscosity", "vorticity", "cohesion", "surface_tension", "scorr_k", "scorr_n",
                  "scorr_dq", "color", "color_scheme", "speed_max", "opacity"}


def _parse_materials(c: _Checker, raw: dict) -> dict[str, Material]:
    materials = dict(BUILTIN_MATERIALS)
    for name, entry in raw.items():
        p = f"materials.{name}."
        entry = c.table(entry, f"materials.{name}")
        c.known(entry, p, _MATERIAL_KEYS)
        base = BUILTIN_MATERIALS.get(name, Material(name))
        color = c.vec3(entry, p, "color", base.color)
        if any(not 0.0 <= v <= 1.0 for v in color):
            c.fail(p + "color", f"components must be in [0, 1], got {list(color)}")
        # kappa is given either directly (cohesion) or through sigma (surface_tension); one replaces the other
        if "cohesion" in entry and "surface_tension" in entry:
            c.fail(p + "surface_tension", "give cohesion [m/s^2] or surface_tension [N/m], not both")
        cohesion = _num(c, entry, p, "cohesion", base.cohesion, _non_negative)
        surface_tension = None if "cohesion" in entry else base.surface_tension
        surface_tension = _num(c, entry, p, "surface_tension", surface_tension, _non_negative)
        if "surface_tension" in entry:
            cohesion = 0.0
        materials[name] = Material(
            name=name,
            kind=c.string(entry, p, "kind", base.kind, choices=(FLUID, RIGID)),
            density=_num(c, entry, p, "density", base.density, _positive),
            viscosity=_num(c, entry, p, "viscosity", base.viscosity, (lambda v: 0 <= v <= 1, "in [0, 1]")),
            vorticity=_num(c, entry, p, "vorticity", base.vorticity, _non_negative),
            cohesion=cohesion,
            surface_tension=surface_tension,
            scorr_k=_num(c, entry, p, "scorr_k", base.scorr_k, _non_negative),
            scorr_n=_num(c, entry, p, "scorr_n", base.scorr_n, _positive),
            scorr_dq=_num(c, entry, p, "scorr_dq", base.scorr_dq, (lambda v: 0 < v < 1, "in (0, 1)")),
            color=color,
            color_scheme=c.string(entry, p, "color_scheme", base.color_scheme, choices=(COLOR_MATERIAL, COLOR_VELOCITY)),
            speed_max=_num(c, entry, p, "speed_max", base.speed_max, _positive),
            opacity=_num(c, entry, p, "opacity", base.opacity, (lambda v: 0 <= v <= 1, "in [0, 1]")),
        )
    return materials


def _shaped_block(c: _Checker, entry: dict, key: str, shape: str, materials, domain: DomainParams):
    """The material, bounds (lower, upper) and sphere (center, radius; None for a box) of a [[fluid]] or
    [[rigid]] entry `key`: its material must exist and be of the entry's kind, and it must lie in the domain."""
    p = key + "."
    fluid = key.startswith("fluid")
    material = c.string(entry, p, "material", _REQUIRED)
    if material not in materials:
        c.fail(p + "material", f"unknown material {material!r} (known: {', '.join(sorted(materials))})")
    if fluid and materials[material].kind != FLUID:
        c.fail(p + "material", f"{material!r} is a rigid material; a [[fluid]] block needs a fluid")
    if not fluid and materials[material].kind != RIGID:
        c.fail(p + "material", f"{material!r} is a fluid material; a [[rigid]] body needs a rigid one")
    center = radius = None
    if shape == "box":
        lower = c.vec3(entry, p, "lower", _REQUIRED)
        upper = c.vec3(entry, p, "upper", _REQUIRED)
        c.box(lower, upper, key)
    else:
        center = c.vec3(entry, p, "center", _REQUIRED)
        radius = _num(c, entry, p, "radius", _REQUIRED, _positive)
        lower = tuple(x - radius for x in center)
        upper = tuple(x + radius for x in center)
    tol = 1e-9
    if any(lower[a] < domain.lower[a] - tol or upper[a] > domain.upper[a] + tol for a in range(3)):
        c.fail(key, f"{'block' if fluid else 'body'} {list(lower)}..{list(upper)} lies outside the domain")
    return material, lower, upper, center, radius


def _parse_fluids(c: _Checker, raw: Any, materials, domain: DomainParams, particles: ParticleParams):
    if not isinstance(raw, list) or not raw:
        c.fail("fluid", "expected at least one [[fluid]] block")
    blocks = []
    for k, entry in enumerate(raw):
        p = f"fluid[{k}]."
        entry = c.table(entry, f"fluid[{k}]")
        shape = c.string(entry, p, "shape", "box", choices=("box", "sphere"))
        if shape == "box":
            c.known(entry, p, {"material", "shape", "lower", "upper", "velocity"})
        else:
            c.known(entry, p, {"material", "shape", "center", "radius", "velocity"})
        material, lower, upper, center, radius = _shaped_block(c, entry, f"fluid[{k}]", shape, materials, domain)
        tol = 1e-9
        if any(upper[a] - lower[a] < particles.spacing - tol for a in range(3)):
            c.fail(
                f"fluid[{k}]",
                f"block holds no particle: each side must be at least the lattice spacing 2r = {particles.spacing} m",
            )
        velocity = c.vec3(entry, p, "velocity", (0.0, 0.0, 0.0))
        blocks.append(FluidBlock(material, lower, upper, velocity, shape, center, radius))
    for a in range(len(blocks)):
        for b in range(a):
            A, B = blocks[a], blocks[b]
            if all(A.lower[k] < B.upper[k] and B.lower[k] < A.upper[k] for k in range(3)):
                c.fail(f"fluid[{a}]", f"overlaps fluid[{b}]")
    return tuple(blocks)


def _parse_rigids(c: _Checker, raw: Any, materials, domain: DomainParams, particles: ParticleParams, fluids):
    if not isinstance(raw, list):
        c.fail("rigid", "expected an array of tables [[rigid]]")
    bodies = []
    tol = 1e-9
    for k, entry in enumerate(raw):
        p = f"rigid[{k}]."
        entry = c.table(entry, f"rigid[{k}]")
        shape = c.string(entry, p, "shape", _REQUIRED, choices=("box", "sphere"))
        motion = {"material", "shape", "velocity", "angular_velocity"}
        c.known(entry, p, motion | ({"lower", "upper"} if shape == "box" else {"center", "radius"}))
        material, lower, upper, center, radius = _shaped_block(c, entry, f"rigid[{k}]", shape, materials, domain)
        # shape matching needs a body that spans all three axes: at least two lattice sites along each
        if any(upper[a] - lower[a] < 2.0 * particles.spacing - tol for a in range(3)):
            c.fail(f"rigid[{k}]", f"body too small: each side must be at least 2 lattice spacings = {2 * particles.spacing} m")
        body = RigidBlock(material, lower, upper, c.vec3(entry, p, "velocity", (0.0, 0.0, 0.0)),
                          c.vec3(entry, p, "angular_velocity", (0.0, 0.0, 0.0)), shape, center, radius)
        for b, other in enumerate(bodies):
            if all(body.lower[a] < other.upper[a] and other.lower[a] < body.upper[a] for a in range(3)):
                c.fail(f"rigid[{k}]", f"overlaps rigid[{b}]")
        bodies.append(body)
    return tuple(bodies)


def _parse_colliders(c: _Checker, raw: Any, domain: DomainParams) -> tuple[ColliderSpec, ...]:
    if not isinstance(raw, list):
        c.fail("colliders", "expected an array of tables [[colliders]]")
    out = []
    for k, entry in enumerate(raw):
        p = f"colliders[{k}]."
        entry = c.table(entry, f"colliders[{k}]")
        shape = c.string(entry, p, "shape", _REQUIRED, choices=("box", "sphere"))
        common = dict(
            friction=_num(c, entry, p, "friction", 0.0, _non_negative),
            restitution=_num(c, entry, p, "restitution", 0.0, _unit),
        )
        if shape == "box":
            c.known(entry, p, {"shape", "lower", "upper", "friction", "restitution"})
            lower = c.vec3(entry, p, "lower", _REQUIRED)
            upper = c.vec3(entry, p, "upper", _REQUIRED)
            c.box(lower, upper, f"colliders[{k}]")
            out.append(ColliderSpec("box", lower=lower, upper=upper, **common))
        else:
            c.known(entry, p, {"shape", "center", "radius", "friction", "restitution"})
            center = c.vec3(entry, p, "center", _REQUIRED)
            radius = _num(c, entry, p, "radius", _REQUIRED, _positive)
            out.append(ColliderSpec("sphere", center=center, radius=radius, **common))
        if not all(domain.lower[a] <= (center[a] if shape == "sphere" else 0.5 * (lower[a] + upper[a])) <= domain.upper[a] for a in range(3)):
            c.fail(f"colliders[{k}]", "lies outside the domain")
    return tuple(out)


def _parse_camera(c: _Checker, raw: dict) -> CameraParams:
    p = "camera."
    c.known(raw, p, set(CameraParams.__dataclass_fields__))
    d = CameraParams((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    position = c.vec3(raw, p, "position", _REQUIRED)
    target = c.vec3(raw, p, "target", _REQUIRED)
    up = c.vec3(raw, p, "up", d.up)
    if math.dist(position, target) == 0.0:
        c.fail(p + "target", "must differ from camera.position")
    forward = [t - q for t, q in zip(target, position)]
    cross = [forward[1] * up[2] - forward[2] * up[1], forward[2] * up[0] - forward[0] * up[2], forward[0] * up[1] - forward[1] * up[0]]
    if math.hypot(*cross) == 0.0:
        c.fail(p + "up", f"must not be parallel to the view direction, got {list(up)}")
    fov = _num(c, raw, p, "fov", d.fov, (lambda v: 1.0 <= v <= 170.0, "in [1, 170] degrees"))
    return CameraParams(position, target, up, fov)


_TOP_KEYS = {"name", "description", "simulation", "domain", "particles", "fluid", "colliders", "materials", "rigid",
             "camera"}


def scene_from_dict(raw: dict, source: str = "<scene>") -> Scene:
    """Validate a parsed scene table and build a :class:`Scene`; ``source`` names the file in errors."""
    c = _Checker(source)
    c.known(raw, "", _TOP_KEYS)
    name = c.string(raw, "", "name", _REQUIRED)
    description = c.string(raw, "", "description", "")
    simulation = _parse_simulation(c, c.table(raw.get("simulation", {}), "simulation"))
    domain = _parse_domain(c, c.table(_required(c, raw, "domain"), "domain"))
    particles = _parse_particles(c, c.table(_required(c, raw, "particles"), "particles"))
    materials = _parse_materials(c, c.table(raw.get("materials", {}), "materials"))
    fluids = _parse_fluids(c, _required(c, raw, "fluid"), materials, domain, particles)
    colliders = _parse_colliders(c, raw.get("colliders", []), domain)
    rigids = _parse_rigids(c, raw.get("rigid", []), materials, domain, particles, fluids)
    min_side = min(u - l for u, l in zip(domain.upper, domain.lower))
    if min_side < 2.0 * particles.spacing:
        c.fail("particles.radius", f"{particles.radius} m is too large for the domain (smallest side {min_side} m)")
    camera = _parse_camera(c, c.table(raw["camera"], "camera")) if "camera" in raw else None
    import copy

    return Scene(name, description, source, simulation, domain, particles, fluids, colliders, materials, camera,
                 rigids, copy.deepcopy(raw))


def _required(c: _Checker, raw: dict, key: str):
    if key not in raw:
        c.fail(key, "missing required section")
    return raw[key]


# ----------------------------------------------------------------------------------------------------------
# loading and overrides


def bundled_scenes() -> dict[str, Path]:
    """Names and paths of the scenes shipped inside the package."""
    root = resources.files("pbf_warp.scenes")
    return {Path(p.name).stem: Path(str(p)) for p in sorted(root.iterdir(), key=lambda p: p.name) if p.name.endswith(".toml")}


def resolve_scene_path(name_or_path: str | Path) -> Path:
    """A bundled scene's path by name, or the given path to a ``.toml`` file."""
    text = str(name_or_path)
    bundled = bundled_scenes()
    if text in bundled:
        return bundled[text]
    path = Path(text)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise SceneError(f"{text}: no such scene file")
        return path
    raise SceneError(f"{text}: unknown scene (bundled: {', '.join(bundled)}; or give a path to a .toml file)")


def parse_override_value(text: str) -> Any:
    """A --set value: read as a TOML value (number, boolean, array, quoted string), else taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict, overrides: dict[str, Any], source: str) -> dict:
    """Set dotted keys (``simulation.iterations``, ``fluid.0.velocity``) in a parsed scene table."""
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise SceneError(f"{source}: override {key!r}: expected a dotted key such as 'simulation.iterations'")
        parts = key.replace("[", ".").replace("]", "").split(".")
        node: Any = raw
        for depth, part in enumerate(parts[:-1]):
            where = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise SceneError(f"{source}: {where}: no such entry (override {key})")
                node = node[int(part)]
            elif isinstance(node, dict):
                if part not in node:
                    if part not in _TOP_KEYS and depth == 0:
                        hint = _closest(part, _TOP_KEYS)
                        raise SceneError(
                            f"{source}: {where}: unknown key" + (f" (did you mean '{hint}'?)" if hint else "")
                        )
                    node[part] = {}
                node = node[part]
            else:
                raise SceneError(f"{source}: {where}: is not a table (override {key})")
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise SceneError(f"{source}: {key}: no such entry")
            node[int(last)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise SceneError(f"{source}: {key}: parent is not a table")
    return raw


def load_scene(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> Scene:
    """Load a bundled scene by name, or a ``.toml`` file by path, and validate it.

    overrides: dotted keys and values applied before validation, e.g. ``{"simulation.iterations": 6}``.
    Raises SceneError naming the file and the key for any problem.
    """
    path = resolve_scene_path(name_or_path)
    source = path.name if path.parent == Path(str(resources.files("pbf_warp.scenes"))) else str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{source}: cannot read: {e}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{source}: TOML syntax error: {e}") from None
    if overrides:
        raw = apply_overrides(raw, dict(overrides), source)
    return scene_from_dict(raw, source)
