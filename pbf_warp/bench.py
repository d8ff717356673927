"""The standard benchmark: a block of water on the rest lattice released in a box twice its width.

Spacing 2r, h = 4r (26 neighbours strictly inside h on the lattice), 4 iterations, vorticity and XSPH on;
timed over substeps 20-60 after release. ``pbf-warp bench`` prints ms per substep and ns per particle per
substep for each size, and at the end the performance table (Markdown, ``performance_table``) with the CPU model
or the GPU card named, as the README's tables are made.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from .scene import scene_from_dict
from .simulator import Simulator

RADIUS = 0.004  # m
WARMUP_SUBSTEPS = 20
TIMED_SUBSTEPS = 40


def standard_scene(particle_count: int):
    """A cube of n^3 ~ particle_count water particles in the corner of a box 2L wide, 1.5L tall (L = 2 r n)."""
    n = max(4, int(round(particle_count ** (1.0 / 3.0))))
    side = n * 2.0 * RADIUS
    raw = {
        "name": f"bench_{n**3}",
        "description": "standard benchmark block",
        # the substep a quarter of a 60 fps frame at every size, as in every figure so far: the depth rule (Simulator)
        # would give the deeper cubes more (5 at 64k, 7 at 1M) and so a different workload
        "simulation": {"fps": 60, "substeps": 4, "iterations": 4, "max_depth_number": 0.0},
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [2 * side, 1.5 * side, 2 * side]},
        "particles": {"radius": RADIUS},
        "fluid": [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [side, side, side]}],
    }
    return scene_from_dict(raw, "bench")


@dataclass
class BenchResult:
    device: str
    particles: int
    substeps: int
    iterations: int
    ms_per_substep: float
    ns_per_particle_substep: float
    mean_neighbors: float
    neighbor_overflow: int
    bytes_per_particle: float
    phases_ms: dict
    cpu_ms_per_substep: float = 0.0  # the process's CPU time [ms] per substep, every thread's (CPU device only)
    # the 1-minute load average before and after the timed substeps (None where the OS does not tell): this machine's
    # runnable threads, the benchmark's own included, so other jobs here show in it (other virtual machines on the
    # same host do not)
    load_average: list | None = None
    # the processor or card by name (device_model): the CPU's model and core count, or the CUDA device's name
    device_model: str = ""


def device_model(device) -> str:
    """The machine a figure was measured on, by name: a CUDA device's name (e.g. "NVIDIA H100 80GB HBM3"), or the
    CPU's model from /proc/cpuinfo (Linux; else what the platform module says) with its core count."""
    device = wp.get_device(device)
    if device.is_cuda:
        return device.name
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    return f"{model}, {os.cpu_count()} cores"


def _ns_per_pair(ms_per_substep: float, particles: int, neighbors: float) -> float:
    """ns per neighbour pair and substep: the substep's time over particles x mean neighbours."""
    return 1e6 * ms_per_substep / (particles * max(neighbors, 1e-9))


def performance_table(results, baseline: bool = True) -> str:
    """The performance table of a run (Markdown): one row a size, the machine named above it."""
    if not results:
        return ""
    r0 = results[0]
    lines = [f"pbf-warp bench on {r0.device.split(' ')[0]}: {r0.device_model}; warp {wp.config.version}, "
             f"{r0.iterations} iterations, substeps {WARMUP_SUBSTEPS}-{WARMUP_SUBSTEPS + TIMED_SUBSTEPS}", ""]
    head = ["particles", "ms/substep", "ns/particle", "ns/neighbour pair", "neighbours", "overflow", "B/particle"]
    if baseline:
        head += ["Warp example_sph ms/substep", "its ns/particle", "its ns/neighbour pair (its neighbours)"]
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in results:
        row = [f"{r.particles:,}", f"{r.ms_per_substep:.2f}", f"{r.ns_per_particle_substep:.0f}",
               f"{_ns_per_pair(r.ms_per_substep, r.particles, r.mean_neighbors):.1f}", f"{r.mean_neighbors:.1f}",
               f"{r.neighbor_overflow}", f"{r.bytes_per_particle:.0f}"]
        if baseline:
            b = getattr(r, "baseline", None)
            if b:
                pair = _ns_per_pair(b["ms_per_substep"], b["particles"], b["mean_neighbors"])
                row += [f"{b['ms_per_substep']:.2f}", f"{b['ns_per_particle_substep']:.0f}",
                        f"{pair:.1f} ({b['mean_neighbors']:.1f})"]
            else:
                row += ["—", "—", "—"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _array_bytes(*objects) -> int:
    """Bytes of the Warp arrays held by these objects' attributes (and by the structs among them)."""
    seen, total = set(), 0
    for obj in objects:
        for value in vars(obj).values():
            items = [value]
            if hasattr(value, "_cls") or type(value).__name__.startswith("StructInstance"):
                items = [getattr(value, k) for k in dir(value) if not k.startswith("_")]
            for a in items:
                if isinstance(a, wp.array) and a.ptr not in seen and a.ptr:
                    seen.add(a.ptr)
                    total += a.capacity
    return total


def _phase_times(sim: Simulator, substeps: int, clock=time.perf_counter) -> dict:
    """ms per substep of each phase of SolverPBF.step, timed one by one with a device sync around each. clock: the
    wall clock, or e.g. time.thread_time (the CPU time of this thread, where every launch runs on it)."""
    solver = sim.solver
    totals = {name.lstrip("_"): 0.0 for name in solver.PHASES}
    originals = {name: getattr(solver, name) for name in solver.PHASES}

    def timed(name, fn):
        def run(*args, **kwargs):
            wp.synchronize_device(sim.device)
            t = clock()
            fn(*args, **kwargs)
            wp.synchronize_device(sim.device)
            totals[name.lstrip("_")] += clock() - t

        return run

    for name, fn in originals.items():
        setattr(solver, name, timed(name, fn))
    try:
        for _ in range(substeps):
            solver.step(sim.state, sim.state, sim.dt)
    finally:
        for name in originals:
            delattr(solver, name)  # back to the class's methods
    return {k: 1e3 * v / substeps for k, v in totals.items()}


def _mean_neighbors(sim: Simulator) -> float:
    from .kernels.pbf import count_neighbors

    from .solver import hash_grid_dims

    counts = wp.zeros(sim.particle_count, dtype=int, device=sim.device)
    grid = wp.HashGrid(*hash_grid_dims(sim.scene.domain, sim.model.smoothing_radius), device=sim.device)
    grid.build(sim.state.particle_x, sim.model.smoothing_radius)
    wp.launch(count_neighbors, sim.particle_count, [grid.id, sim.state.particle_x, sim.model.smoothing_radius],
              [counts], device=sim.device)
    return float(counts.numpy().mean())


def run_one(particle_count: int, device) -> BenchResult:
    device = wp.get_device(device)
    free_before = device.free_memory if device.is_cuda else 0
    sim = Simulator(standard_scene(particle_count), device=device)
    if device.is_cuda:
        used = free_before - device.free_memory  # everything the simulation holds on the card
    else:
        used = _array_bytes(sim.model, sim.model.particles, sim.model.boundary, sim.state, sim.solver,
                            sim.solver.particles, sim.solver.neighbors)
    dt = sim.dt
    with wp.ScopedDevice(sim.device):
        for _ in range(WARMUP_SUBSTEPS):
            sim.solver.step(sim.state, sim.state, dt)
        graph = None
        if sim.device.is_cuda:
            with wp.ScopedCapture(device=sim.device) as cap:
                sim.solver.step(sim.state, sim.state, dt)
            graph = cap.graph
        wp.synchronize_device(sim.device)
        load0 = _load_average()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(TIMED_SUBSTEPS):
            if graph is not None:
                wp.capture_launch(graph)
            else:
                sim.solver.step(sim.state, sim.state, dt)
        wp.synchronize_device(sim.device)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        load1 = _load_average()
    ms = 1e3 * elapsed / TIMED_SUBSTEPS
    phases = _phase_times(sim, 10)
    return BenchResult(
        device=f"{sim.device.alias} ({sim.device.name})",
        particles=sim.particle_count,
        substeps=TIMED_SUBSTEPS,
        iterations=sim.params.iterations,
        ms_per_substep=ms,
        ns_per_particle_substep=1e6 * ms / sim.particle_count,
        mean_neighbors=_mean_neighbors(sim),
        neighbor_overflow=sim.solver.neighbor_overflow,
        bytes_per_particle=used / sim.particle_count,
        phases_ms=phases,
        cpu_ms_per_substep=0.0 if sim.device.is_cuda else 1e3 * cpu / TIMED_SUBSTEPS,
        load_average=None if load0 is None or load1 is None else [load0, load1],
        device_model=device_model(sim.device),
    )


def _load_average() -> float | None:
    """This machine's 1-minute load average, None where the OS does not tell it."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


@dataclass
class BaselineResult:
    name: str
    particles: int
    ms_per_substep: float
    ns_per_particle_substep: float
    mean_neighbors: float


def warp_sph_baseline(particle_count: int, device) -> BaselineResult:
    """NVIDIA Warp's own SPH example (warp.examples.core.example_sph), resized to about particle_count particles.

    The example fixes its box (80^3) and derives the particle count from its smoothing length h; we choose h for
    the count, set the quantities the example derives from h the way its constructor does, and time its own
    step() (several substeps) after a warm-up, dividing by the substeps it takes.
    """
    import contextlib
    import io

    import warp.examples.core.example_sph as sph

    device = wp.get_device(device)
    with wp.ScopedDevice(device), contextlib.redirect_stdout(io.StringIO()):
        ex = sph.Example(stage_path=None)
        h = (ex.height * (ex.width / 4.0) * (ex.height / 4.0) / particle_count) ** (1.0 / 3.0)
        ex.smoothing_length = h
        ex.particle_mass = 0.01 * h**3
        ex.dt = 0.01 * h
        ex.n = int(ex.height * (ex.width / 4.0) * (ex.height / 4.0) / h**3)
        ex.sim_step_to_frame_ratio = max(1, int(32 / h))
        ex.density_normalization = (315.0 * ex.particle_mass) / (64.0 * np.pi * h**9)
        ex.pressure_normalization = -(45.0 * ex.particle_mass) / (np.pi * h**6)
        ex.viscous_normalization = (45.0 * ex.dynamic_visc * ex.particle_mass) / (np.pi * h**6)
        ex.x = wp.empty(ex.n, dtype=wp.vec3)
        ex.v = wp.zeros(ex.n, dtype=wp.vec3)
        ex.rho = wp.zeros(ex.n, dtype=float)
        ex.a = wp.zeros(ex.n, dtype=wp.vec3)
        wp.launch(sph.initialize_particles, ex.n, [ex.x, h, ex.width, ex.height, ex.length])
        grid_size = int(ex.height / (4.0 * h))
        ex.grid = wp.HashGrid(grid_size, grid_size, grid_size)
        ex.step()  # warm-up: compiles, and lets the block start to fall
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        ex.step()
        wp.synchronize_device(device)
        elapsed = (time.perf_counter() - t0) / ex.sim_step_to_frame_ratio
        from .kernels.pbf import count_neighbors

        counts = wp.zeros(ex.n, dtype=int)
        ex.grid.build(ex.x, h)
        wp.launch(count_neighbors, ex.n, [ex.grid.id, ex.x, h], [counts])
        mean = float(counts.numpy().mean())
    ms = 1e3 * elapsed
    return BaselineResult("warp example_sph", ex.n, ms, 1e6 * ms / ex.n, mean)


DEFAULT_SIZES = {"cpu": [16_000, 64_000, 256_000], "cuda": [64_000, 256_000, 1_000_000, 4_000_000]}


def run(sizes, device, as_json: bool = False, baseline: bool = True) -> list[BenchResult]:
    results = []
    for n in sizes:
        r = run_one(n, device)
        b = warp_sph_baseline(n, device) if baseline else None
        r.baseline = asdict(b) if b else None
        results.append(r)
        if not as_json:
            print(
                f"{r.particles:>9d} particles  {r.ms_per_substep:9.2f} ms/substep  "
                f"{r.ns_per_particle_substep:8.1f} ns/particle/substep  {r.mean_neighbors:5.1f} neighbours  "
                f"{r.bytes_per_particle:6.0f} B/particle  overflow {r.neighbor_overflow}  "
                f"[{r.device}, {r.iterations} iterations, substeps {WARMUP_SUBSTEPS}-{WARMUP_SUBSTEPS + TIMED_SUBSTEPS}]",
                flush=True,
            )
            if r.cpu_ms_per_substep:
                load = (f"; load average {r.load_average[0]:.2f} -> {r.load_average[1]:.2f} on {os.cpu_count()} "
                        "cores" if r.load_average else "")
                print(f"           process CPU time {r.cpu_ms_per_substep:.2f} ms/substep (all threads; other jobs on "
                      f"the machine lengthen the wall time, not this){load}", flush=True)
            print("           phases, ms/substep (each timed alone): "
                  + "  ".join(f"{k} {v:.2f}" for k, v in r.phases_ms.items()), flush=True)
            ours_pair = _ns_per_pair(r.ms_per_substep, r.particles, r.mean_neighbors)
            print(f"           pbf-warp: {r.ns_per_particle_substep:.1f} ns/particle, {ours_pair:.2f} ns/neighbour pair "
                  f"per substep ({2 * r.iterations + 4} neighbour passes: list build, warm delta p, {r.iterations} x "
                  "(lambda, delta p), vorticity, confinement + XSPH)", flush=True)
            if b:
                pair = _ns_per_pair(b.ms_per_substep, b.particles, b.mean_neighbors)
                print(f"           baseline {b.name} at {b.particles} particles: {b.ms_per_substep:.2f} ms/substep, "
                      f"{b.ns_per_particle_substep:.1f} ns/particle, {pair:.2f} ns/neighbour pair per substep "
                      f"({b.mean_neighbors:.1f} neighbours; 2 hash-grid passes: density, forces)", flush=True)
    if as_json:
        print(json.dumps([{**asdict(r), "baseline": r.baseline} for r in results], indent=2))
    else:
        print("\n" + performance_table(results, baseline), flush=True)
    return results


def parse_sizes(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        part = part.strip().lower()
        mult = 1
        if part.endswith("k"):
            mult, part = 1000, part[:-1]
        elif part.endswith("m"):
            mult, part = 1_000_000, part[:-1]
        value = float(part) * mult
        if not np.isfinite(value) or value < 64:
            raise ValueError(f"--sizes {text!r}: each size must be a number of particles >= 64")
        out.append(int(value))
    return out
