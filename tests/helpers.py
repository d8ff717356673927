"""Shared helpers for the tests: small scenes built in code, and the devices to test on."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import warp as wp

from pbf_warp._warp import init_warp
from pbf_warp.scene import scene_from_dict

init_warp()

CUDA = wp.get_cuda_device_count() > 0
requires_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device on this machine")


def tank_scene(nx=10, ny=20, nz=10, radius=0.004, headroom=1.5, **sections):
    """A block of water nx x ny x nz particles filling the bottom of a box of the same width."""
    s = 2.0 * radius
    raw = {
        "name": "tank",
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [nx * s, ny * s * headroom, nz * s]},
        "particles": {"radius": radius},
        "fluid": [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [nx * s, ny * s, nz * s]}],
    }
    return scene_from_dict(merge(raw, sections), "tank")


def merge(raw: dict, changes: dict) -> dict:
    """raw with the tables in changes merged in (one level deep per table; lists replaced)."""
    out = copy.deepcopy(raw)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


# -- distributed runs (tests/test_distributed.py, tests/mpi_worker.py)
EXACT_FRAMES = 1  # frames over which a distributed run must equal the single-rank one to float rounding
DAM_BREAK_FRAMES = 18  # the dam break's front reaches the far wall at about frame 17
BODY_FRAMES = 2  # frames of floating_balls compared with the single-rank run


def wide_tank():
    """A low, wide block of water (30 x 6 x 4 particles, r = 1 cm) spreading in a tank 30 h long: wide enough
    that 2 or 3 slabs with their halos each hold only part of it."""
    return tank_scene(nx=30, ny=6, nz=4, radius=0.01, headroom=3.0,
                      domain={"lower": [0.0, 0.0, 0.0], "upper": [1.2, 0.36, 0.08]},
                      fluid=[{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [0.6, 0.12, 0.08]}])


def floating_balls():
    """A styrofoam-like scene cut across its bodies: a water layer 60 x 5 x 6 particles (r = 1 cm) in a tank
    1.2 m long, and three styrofoam balls (r = 4 cm) thrown in at a third, half and two thirds of its length,
    where the cuts of 2 and 3 ranks fall, so that every rank border runs through a body."""
    balls = [{"material": "styrofoam", "shape": "sphere", "center": [x, 0.13, 0.06], "radius": 0.04,
              "velocity": [0.0, -0.5, 0.0]} for x in (0.4, 0.6, 0.8)]
    balls[1]["angular_velocity"] = [0.0, 0.0, 4.0]
    return tank_scene(nx=60, ny=5, nz=6, radius=0.01, domain={"lower": [0.0, 0.0, 0.0], "upper": [1.2, 0.3, 0.12]},
                      rigid=balls)


def narrow_column():
    """Water 2 lattice planes thin along a long tank (2 x 6 x 4 particles, r = 1 cm) under a styrofoam box of
    2 x 2 x 2 particles: cut by count, 3 ranks get one plane each but the middle rank (none), and the box lies
    across the other two."""
    return tank_scene(nx=2, ny=6, nz=4, radius=0.01, domain={"lower": [0.0, 0.0, 0.0], "upper": [1.0, 0.3, 0.08]},
                      rigid=[{"material": "styrofoam", "shape": "box", "lower": [0.0, 0.14, 0.02],
                              "upper": [0.04, 0.18, 0.06]}])


def oil_water_small():
    """The bundled oil_water scene at r = 8 mm (900 particles of two densities: the multiphase solve)."""
    from pbf_warp.scene import load_scene

    return load_scene("oil_water", overrides={"particles.radius": 0.008})


def dam_break_small():
    """The bundled dam break at r = 8 mm (1458 particles)."""
    from pbf_warp.scene import load_scene

    return load_scene("dam_break", overrides={"particles.radius": 0.008})


def dam_break_stats(x: np.ndarray, rho: np.ndarray, scene) -> tuple[float, float, float]:
    """Front position [m] (pbf_warp.validation_cases.front_position), mean density / rho0 [-] and density error
    mean |rho / rho0 - 1| [-] of a dam break frame."""
    from pbf_warp.validation_cases import front_position

    rho0 = scene.materials[scene.fluids[0].material].density
    return front_position(x, scene.particles.radius), float(np.mean(rho) / rho0), float(np.mean(np.abs(rho / rho0 - 1)))


def interface_mark_expected(sim) -> np.ndarray:
    """Brute force over the solver's last neighbour lists: True for each slot whose list holds a particle of
    another material (what the several-material passes' interface mark, Neighbors.mixed, should say)."""
    nb, n = sim.solver.neighbors, sim.particle_count
    count = np.minimum(nb.count.numpy()[:n], nb.index.shape[1])
    index = nb.index.numpy()[:n]
    material = sim.solver.particles.material.numpy()[:n]  # slot order, as the lists
    inside = np.arange(index.shape[1])[None, :] < count[:, None]
    return (inside & (material[index] != material[:, None])).any(axis=1)
