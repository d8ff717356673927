"""Model (what does not change during a run) and State (what does), built from a Scene.

Following NVIDIA Newton's split: the Model holds materials, per-particle constants, the container, the
colliders and the wall tables; a State holds positions and velocities; the solver advances one State to the
next and keeps its own scratch.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels.boundary import COLLIDER_BOX, COLLIDER_SPHERE, Boundary, Collider, Domain
from .kernels.pbf import Particles
from .kernels.rigid import Bodies
from .materials import RIGID, material_cohesion
from .scene import Scene, SceneError
from .sph import KernelCoefficients, RestLattice, edge_tables, poly6, wall_moment_tables, wall_tables

# materials one scene may use together: the several-material passes read a neighbour's from one byte
# (kernels/pbf.py Neighbors.material)
MAX_MATERIALS = 256


class State:
    """Positions [m] and velocities [m/s] of all particles, shape [particle_count, 3]."""

    def __init__(self, particle_count: int, device):
        self.particle_count = particle_count
        self.particle_x = wp.zeros(particle_count, dtype=wp.vec3, device=device)
        self.particle_v = wp.zeros(particle_count, dtype=wp.vec3, device=device)

    def assign(self, other: "State"):
        wp.copy(self.particle_x, other.particle_x)
        wp.copy(self.particle_v, other.particle_v)


def lattice_counts(lower, upper, spacing: float) -> list[int]:
    """Lattice points along each axis of the box lower..upper [m] at the given spacing [m]."""
    return [int(math.floor((hi - lo) / spacing + 1e-6)) for lo, hi in zip(lower, upper)]


# A rigid sphere's particles lie on the rest lattice tilted so that this lattice direction points up (+y), the
# direction farthest from the normals of the lattice's planes of low index ((100), (110), (111), (210), (211): at
# least 17.6 degrees from each). On the untilted lattice a sphere rests on a flat facet of 3 x 3 particles parallel
# to the floor, and the fluid's floor layer, on the same lattice, sits in that facet's hollows and is never pushed
# out: a boba pearl of 1150 kg/m^3 stayed 2.75-2.90 r above the floor from 1 s to 4 s (tests/test_rigid.py's pool,
# benchmarks/sphere_tilt.py up=0,1,0; a 45 degree turn about y alone, which keeps the facet flat, 2.8 r). Tilted, it
# reaches the floor and stays: 1.55-1.62 r from 1.5 s to 4 s (other tilts tried 1.53-1.68 r), the water squeezed out
# from under it as from under a real sphere.
SPHERE_LATTICE_UP = (0.22, 0.21, 0.953)


def rotation_to_y(u) -> np.ndarray:
    """The rotation [3 x 3] that takes direction u to +y, about their common normal (Rodrigues' formula); the
    identity for u along +y."""
    u = np.asarray(u, np.float64) / np.linalg.norm(u)
    k = np.cross(u, [0.0, 1.0, 0.0])
    sin, cos = float(np.linalg.norm(k)), float(u[1])
    if sin < 1e-12:
        return np.eye(3) if cos > 0.0 else np.diag([1.0, -1.0, -1.0])
    k /= sin
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sin * kx + (1.0 - cos) * kx @ kx


def sphere_lattice_rotation() -> np.ndarray:
    """The rotation [3 x 3] that takes SPHERE_LATTICE_UP to +y: how a rigid sphere's lattice is tilted."""
    return rotation_to_y(SPHERE_LATTICE_UP)


def lattice_points(lower, upper, spacing: float) -> np.ndarray:
    """Centres [m] of a cubic lattice of the given spacing [m] filling the box lower..upper, r = spacing / 2 inside."""
    counts = lattice_counts(lower, upper, spacing)
    axes = [lo + 0.5 * spacing + spacing * np.arange(n) for lo, n in zip(lower, counts)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return grid.reshape(-1, 3)



def needs_several_materials(material: np.ndarray, body_count: int) -> bool:
    """Whether the particles need the several-material neighbour passes (kernels/pbf.py neighbor_passes(True)):
    with rigid bodies, and wherever two or more materials share the container: for the mass-weighted solve where
    their densities differ (a particle's mass is its material's), and even at one density, because their per-pair
    terms differ from the one-material passes': cohesion acts within one material only, and s_corr and XSPH take
    the two materials' mean across an interface. The one-material passes apply the particle's own material to
    every neighbour, so two fluids of one density, one of them cohesive, pulled on each other one-sidedly: such a
    block drifted at 0.11 m/s after 0.5 s without gravity (tests/test_invariants.py, the half-cohesive block).
    material: each particle's material index."""
    return bool(body_count > 0 or len(np.unique(material)) > 1)


class Model:
    """Static description of a simulation on one device.

    particle_count; particle_radius r [m]; smoothing_radius h [m]; spacing 2r [m];
    lattice: the rest lattice's volume [m^3] and gradient sum [1/m^2];
    particle_mass [kg] and particle_material (index into material_names), shape [particle_count];
    the material table, shape [material_count]: material_kind (0 fluid, 1 rigid), material_density [kg/m^3],
    material_viscosity [-], material_vorticity [m/s], material_cohesion [m/s^2], and the s_corr constants of
    each material (pbf_warp.kernels.pbf.Particles);
    fluid_count: the fluid particles come first, then the rigid bodies', each body's contiguous;
    body_count, body_start / body_particle_count [body_count], particle_body [particle_count] (-1 for fluid),
    body_rest [particle_count] (offset [m] from the body's centre of mass in the rest shape; 0 for fluid),
    body_material [body_count];
    domain and colliders (warp structs), wall_phi / wall_grad (boundary tables over d in [0, h]);
    gravity [m/s^2]; boundary, particles and bodies: those arrays bundled as the kernels' structs.
    """

    def __init__(self, scene: Scene, device=None, *, max_neighbors: int | None = None):
        from . import memory
        from .solver import MAX_NEIGHBORS

        self.scene = scene
        self.device = wp.get_device(device)
        p = scene.particles
        self.particle_radius = p.radius
        self.smoothing_radius = p.h
        self.spacing = p.spacing
        self.gravity = wp.vec3(*scene.simulation.gravity)
        self.lattice = RestLattice.measure(self.spacing, self.smoothing_radius)

        # materials actually used, in order of first use, so material ids are small and stable
        self.material_names: list[str] = []
        for block in (*scene.fluids, *scene.rigids):
            if block.material not in self.material_names:
                self.material_names.append(block.material)
        self.materials = [scene.materials[n] for n in self.material_names]
        if len(self.material_names) > MAX_MATERIALS:  # the solver keeps each slot's material in a byte
            raise SceneError(f"{scene.source}: materials: the blocks use {len(self.material_names)} materials, at "
                             f"most {MAX_MATERIALS} can be simulated together")

        # refuse a scene too large for the memory before allocating it: the host lattice, then the device arrays
        memory.check_lattice(scene, sum(math.prod(lattice_counts(b.lower, b.upper, self.spacing)) for b in scene.fluids))
        x, v, mat = self._initial_particles(scene)
        xb, vb, mb, rest, start, count = self._initial_bodies(scene)
        self.fluid_count = len(x)
        self.body_count = len(start)
        start = [self.fluid_count + s0 for s0 in start]  # global particle indices
        x, v, mat = np.concatenate([x, xb]), np.concatenate([v, vb]), np.concatenate([mat, mb])
        self.multiphase = self._several_materials(mat, self.body_count)
        memory.check_memory(scene, len(x), self.device, MAX_NEIGHBORS if max_neighbors is None else max_neighbors,
                            several_materials=self.multiphase)
        self.particle_count = len(x)
        self.initial_positions = x
        self.initial_velocities = v
        density = np.array([m.density for m in self.materials], dtype=np.float32)
        d = self.device
        self.particle_material = wp.array(mat.astype(np.int32), dtype=int, device=d)
        mass = (density[mat] * self.lattice.volume).astype(np.float32)
        self.particle_mass = wp.array(mass, dtype=float, device=d)
        self.material_kind = wp.array([1 if m.kind == RIGID else 0 for m in self.materials], dtype=int, device=d)
        self.material_density = wp.array(density, dtype=float, device=d)
        # a rigid body has no flow of its own: XSPH, vorticity confinement and cohesion act on fluids only
        fluid = [0.0 if m.kind == RIGID else 1.0 for m in self.materials]
        self.material_viscosity = wp.array([m.viscosity * f for m, f in zip(self.materials, fluid)], dtype=float, device=d)
        self.material_vorticity = wp.array([m.vorticity * f for m, f in zip(self.materials, fluid)], dtype=float, device=d)
        self.material_cohesion = wp.array([material_cohesion(m, self.smoothing_radius) * f
                                           for m, f in zip(self.materials, fluid)], dtype=float, device=d)
        scorr = np.array([self._scorr_constants(m, scene.simulation) for m in self.materials], dtype=np.float64)
        self.material_scorr_k = wp.array(scorr[:, 0].astype(np.float32), dtype=float, device=d)
        self.material_scorr_n = wp.array(scorr[:, 1].astype(np.float32), dtype=float, device=d)
        self.material_scorr_inv_wq = wp.array(scorr[:, 2].astype(np.float32), dtype=float, device=d)
        self.material_scorr_rest = wp.array(scorr[:, 3].astype(np.float32), dtype=float, device=d)

        particle_body = np.full(self.particle_count, -1, np.int32)
        body_rest = np.zeros((self.particle_count, 3), np.float32)
        for b, (s0, n) in enumerate(zip(start, count)):
            particle_body[s0:s0 + n] = b
        body_rest[self.fluid_count:] = rest
        self.particle_body = wp.array(particle_body, dtype=int, device=d)
        self.body_start = wp.array(np.asarray(start, np.int32), dtype=int, device=d)
        self.body_particle_count = wp.array(np.asarray(count, np.int32), dtype=int, device=d)
        self.body_rest = wp.array(body_rest, dtype=wp.vec3, device=d)
        self.body_material = [self.material_names[mb[s0 - self.fluid_count]] for s0 in start]

        dom = Domain()
        dom.lower = wp.vec3(*scene.domain.lower)
        dom.upper = wp.vec3(*scene.domain.upper)
        dom.friction = scene.domain.friction
        dom.restitution = scene.domain.restitution
        self.domain = dom
        self.colliders = wp.array([self._collider(c) for c in scene.colliders], dtype=Collider, device=d)

        phi, grad = wall_tables(self.spacing, self.smoothing_radius, self.lattice.volume)
        self.wall_phi = wp.array(phi.astype(np.float32), dtype=float, device=d)
        self.wall_grad = wp.array(grad.astype(np.float32), dtype=float, device=d)
        psi, psi_grad = edge_tables(self.spacing, self.smoothing_radius, self.lattice.volume)
        self.edge_phi = wp.array(psi.astype(np.float32), dtype=float, device=d)
        self.edge_grad = wp.array(psi_grad.astype(np.float32), dtype=float, device=d)
        mn, mt = wall_moment_tables(self.spacing, self.smoothing_radius, self.lattice.volume)
        self.wall_moment_n = wp.array(mn.astype(np.float32), dtype=float, device=d)
        self.wall_moment_t = wp.array(mt.astype(np.float32), dtype=float, device=d)

        # the same arrays, bundled for the kernels
        self.boundary = Boundary()
        self.boundary.domain = dom
        self.boundary.colliders = self.colliders
        self.boundary.wall_phi = self.wall_phi
        self.boundary.wall_grad = self.wall_grad
        self.boundary.edge_phi = self.edge_phi
        self.boundary.edge_grad = self.edge_grad
        self.boundary.wall_moment_n = self.wall_moment_n
        self.boundary.wall_moment_t = self.wall_moment_t
        self.particles = Particles()
        self.particles.mass = self.particle_mass
        self.particles.material = self.particle_material
        self.particles.body = self.particle_body
        self.particles.kind = self.material_kind
        self.particles.rest_density = self.material_density
        self.particles.viscosity = self.material_viscosity
        self.particles.vorticity = self.material_vorticity
        self.particles.cohesion = self.material_cohesion
        self.particles.scorr_k = self.material_scorr_k
        self.particles.scorr_n = self.material_scorr_n
        self.particles.scorr_inv_wq = self.material_scorr_inv_wq
        self.particles.scorr_rest = self.material_scorr_rest
        self.particles.multiphase = 1 if self.multiphase else 0
        # the corrected kernel gradient (kernels/pbf.py correct_gradient) where rigid bodies are: without it the
        # fluid's pressure-proportional lattice shear stress holds a slightly heavy body up in deep fluid
        self.particles.corrected = 1 if self.body_count > 0 else 0
        self.bodies = Bodies()
        self.bodies.start = self.body_start
        self.bodies.count = self.body_particle_count
        self.bodies.rest = self.body_rest

    def _several_materials(self, material: np.ndarray, body_count: int) -> bool:
        """Whether the solver takes the several-material passes (needs_several_materials), decided before the
        memory check so that it counts what those passes keep."""
        return needs_several_materials(material, body_count)

    def _scorr_constants(self, material, sim):
        """s_corr of Eq. (13) for one material: k in lambda's unit [m^2], n [-], 1 / W(dq) [m^3], and the value
        (W(2r) / W(dq))^n of the rest spacing [-], which is subtracted so that the rest lattice is in equilibrium."""
        h = self.smoothing_radius
        k = sim.scorr_k if material.scorr_k is None else material.scorr_k
        n = sim.scorr_n if material.scorr_n is None else material.scorr_n
        dq = sim.scorr_dq if material.scorr_dq is None else material.scorr_dq
        w_dq = float(poly6(dq * h, h))
        # 1 / grad_sum converts k from "a compression of k" to lambda [m^2]
        return k / self.lattice.grad_sum, n, 1.0 / w_dq, float(poly6(self.spacing, h) / w_dq) ** n

    @staticmethod
    def _collider(spec) -> Collider:
        c = Collider()
        if spec.shape == "sphere":
            c.shape = COLLIDER_SPHERE
            c.a = wp.vec3(*spec.center)
            c.b = wp.vec3(*spec.center)
            c.radius = spec.radius
        else:
            c.shape = COLLIDER_BOX
            c.a = wp.vec3(*spec.lower)
            c.b = wp.vec3(*spec.upper)
            c.radius = 0.0
        c.friction = spec.friction
        c.restitution = spec.restitution
        return c

    def _initial_particles(self, scene: Scene):
        r = self.particle_radius
        xs, vs, ms = [], [], []
        for k, block in enumerate(scene.fluids):
            pts = lattice_points(block.lower, block.upper, self.spacing)
            keep = np.ones(len(pts), dtype=bool)
            if block.shape == "sphere":
                keep &= np.linalg.norm(pts - np.array(block.center), axis=1) <= block.radius
            for col in scene.colliders:
                keep &= ~col.contains(pts, r)
            for body in scene.rigids:  # the bodies displace the fluid
                keep &= ~body.contains(pts, r)
            pts = pts[keep]
            if len(pts) == 0:
                raise SceneError(f"{scene.source}: fluid[{k}]: block holds no particle outside the colliders")
            xs.append(pts)
            vs.append(np.tile(np.array(block.velocity), (len(pts), 1)))
            ms.append(np.full(len(pts), self.material_names.index(block.material)))
        return (
            np.concatenate(xs).astype(np.float32),
            np.concatenate(vs).astype(np.float32),
            np.concatenate(ms).astype(np.int32),
        )

    def _initial_bodies(self, scene: Scene):
        """The rigid bodies' particles (on the rest lattice of each body's shape), their velocities
        v + omega x (x - c), material ids, rest offsets from each body's centre of mass, and each body's range."""
        xs, vs, ms, rests, start, count = [], [], [], [], [], []
        first = 0
        for k, body in enumerate(scene.rigids):
            pts = lattice_points(body.lower, body.upper, self.spacing)
            keep = np.ones(len(pts), dtype=bool)
            if body.shape == "sphere":  # the ball of lattice points, tilted about its centre (SPHERE_LATTICE_UP)
                centre = np.array(body.center)
                keep &= np.linalg.norm(pts - centre, axis=1) <= body.radius
                pts = (pts - centre) @ sphere_lattice_rotation().T + centre
            for col in scene.colliders:
                keep &= ~col.contains(pts, self.particle_radius)
            pts = pts[keep].astype(np.float64)
            if len(pts) < 4:
                raise SceneError(f"{scene.source}: rigid[{k}]: body holds fewer than 4 particles outside the colliders")
            cm = pts.mean(axis=0)
            xs.append(pts)
            vs.append(np.array(body.velocity) + np.cross(np.array(body.angular_velocity), pts - cm))
            ms.append(np.full(len(pts), self.material_names.index(body.material)))
            rests.append(pts - cm)
            start.append(first)
            count.append(len(pts))
            first += len(pts)
        if not xs:
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.int32),
                    np.zeros((0, 3), np.float32), [], [])
        return (np.concatenate(xs).astype(np.float32), np.concatenate(vs).astype(np.float32),
                np.concatenate(ms).astype(np.int32), np.concatenate(rests).astype(np.float32), start, count)

    def body_rest_centers(self) -> np.ndarray:
        """Each rigid body's centre of mass in the scene's initial placement [m], shape [body_count, 3]."""
        x0 = self.initial_positions.astype(np.float64)
        ranges = zip(self.body_start.numpy(), self.body_particle_count.numpy())
        return np.array([x0[a:a + k].mean(0) for a, k in ranges], np.float32).reshape(-1, 3)

    def state(self) -> State:
        """A new State holding the initial particles."""
        s = State(self.particle_count, self.device)
        s.particle_x.assign(self.initial_positions)
        s.particle_v.assign(self.initial_velocities)
        return s
