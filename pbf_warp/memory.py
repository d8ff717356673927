"""How much memory a scene needs, checked against what the device has before anything is allocated.

The estimate is the sum of what Model, State and SolverPBF allocate, per particle and fixed;
``tests/test_reliability.py`` compares it with the arrays a real Simulator holds, so that it follows the code.
"""

from __future__ import annotations

import math
import os

from .scene import Scene, SceneError

# bytes per particle on the device
_VEC3, _FLOAT, _INT = 12, 4, 4
STATE_BYTES = 2 * _VEC3  # State: particle_x, particle_v
MODEL_BYTES = 2 * _INT + _FLOAT + _VEC3  # Model: particle_material, particle_mass, particle_body, body_rest
# SolverPBF: x_grid (= omega = wall_grad), x_start (= omega_vol), x_pred, x_iter, x_cheb, v_a, v_b; volume_solve,
# density_s, density, lam, lam_acc_s, lam_acc; slot_of; and the particles' mass, material and body in slot order
SOLVER_BYTES = 7 * _VEC3 + 6 * _FLOAT + _INT + _FLOAT + 2 * _INT
# several materials (pbf_warp.model.needs_several_materials): SolverPBF.lam_mass (m lambda, a float) and
# Neighbors.material (each slot's material as one byte)
SEVERAL_MATERIAL_BYTES = _FLOAT + 1
HASH_GRID_BYTES = 2 * 2 * _INT  # solver.CellGrid: key and point_id, 2 n ints each (the radix sort's room)
# UsdExporter's device copies of a frame from CUDA (positions, velocities, densities: its staging arrays), allocated
# at the first exported frame
EXPORT_STAGING_BYTES = 2 * _VEC3 + _FLOAT
# host copies the Model keeps (initial_positions, initial_velocities); on the CPU they share the same memory
HOST_MODEL_BYTES = 2 * _VEC3
# transient host memory while a block's lattice is built (float64 meshgrid, stack and the float32 copies)
HOST_LATTICE_BYTES = 112


class SceneTooLarge(SceneError):
    """The scene would need more memory than the device has."""


def neighbor_bytes(max_neighbors: int) -> int:
    """Per-particle bytes of the neighbour lists: a count, the mixed-materials mark and max_neighbors indices."""
    return _INT * (2 + max_neighbors)


def bytes_per_particle(max_neighbors: int, device) -> int:
    """Bytes per particle on the device (on the CPU the Model's host copies and the lambda pass's pair factors,
    Neighbors.factor, are added)."""
    n = STATE_BYTES + MODEL_BYTES + SOLVER_BYTES + HASH_GRID_BYTES + neighbor_bytes(max_neighbors)
    return n + (0 if device.is_cuda else HOST_MODEL_BYTES + _FLOAT * max_neighbors)


def fixed_bytes(scene: Scene) -> int:
    """Bytes independent of the particle count: the hash grid's cell tables (start and end per cell)."""
    from .solver import hash_grid_dims

    cells = math.prod(hash_grid_dims(scene.domain, scene.particles.h))
    return 2 * _INT * cells


def available_bytes(device) -> int | None:
    """Free memory of a CUDA device, or the host's available RAM for the CPU; None where it cannot be told."""
    if device.is_cuda:
        free = getattr(device, "free_memory", None)
        return int(free) if free else None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gb(b: float) -> str:
    return f"{b / 1e9:.2f} GB"


def check_memory(scene: Scene, particle_count: int, device, max_neighbors: int, *, several_materials: bool,
                 available: int | None = None):
    """Raise SceneTooLarge if particle_count particles of the scene will not fit the device's free memory.
    several_materials: whether the solver takes the several-material passes (pbf_warp.model.needs_several_materials),
    which keep m lambda per particle and a byte copy of the materials (SEVERAL_MATERIAL_BYTES)."""
    per = bytes_per_particle(max_neighbors, device)
    if scene.rigids:  # SolverPBF.particles.grad_corr, the kernel gradient correction (a 3 x 3 matrix per slot)
        per += 9 * _FLOAT
    if several_materials:
        per += SEVERAL_MATERIAL_BYTES
    need = particle_count * per + fixed_bytes(scene)
    have = available_bytes(device) if available is None else available
    if have is not None and need > have:
        raise SceneTooLarge(
            f"{scene.source}: particles.radius: {particle_count:,} particles need about {_gb(need)} on {device} "
            f"({per} bytes per particle), but only {_gb(have)} is free; raise particles.radius or shrink the "
            "fluid blocks (halving r needs 8 times the particles)"
        )
    return need


def check_export(scene: Scene, particle_count: int, device, *, available: int | None = None) -> int:
    """Raise SceneTooLarge if exporting particle_count particles from a CUDA device would not leave room on it for
    the exporter's frame copies (EXPORT_STAGING_BYTES a particle, beyond what the simulation holds already); 0 bytes
    are needed on the CPU, which exports from its own arrays. Returns the bytes needed."""
    if not device.is_cuda:
        return 0
    need = particle_count * EXPORT_STAGING_BYTES
    have = available_bytes(device) if available is None else available
    if have is not None and need > have:
        raise SceneTooLarge(
            f"{scene.source}: particles.radius: exporting {particle_count:,} particles from {device} needs about "
            f"{_gb(need)} more for the frame copies ({EXPORT_STAGING_BYTES} bytes per particle), but only "
            f"{_gb(have)} is free; raise particles.radius or shrink the fluid blocks"
        )
    return need


def check_lattice(scene: Scene, candidate_count: int, *, available: int | None = None):
    """Raise SceneTooLarge if merely building candidate_count lattice points would exhaust the host's RAM."""

    class _Host:
        is_cuda = False

        def __str__(self):
            return "the host"

    have = available_bytes(_Host()) if available is None else available
    need = candidate_count * HOST_LATTICE_BYTES
    if have is not None and need > have:
        raise SceneTooLarge(
            f"{scene.source}: particles.radius: the fluid blocks hold up to {candidate_count:,} lattice points, "
            f"about {_gb(need)} of host memory to build ({HOST_LATTICE_BYTES} bytes per particle), but only "
            f"{_gb(have)} is available; raise particles.radius or shrink the fluid blocks"
        )
