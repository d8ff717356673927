"""What materials and export add to a frame: ``pbf-warp bench --overhead``.

Three simulations of the standard block (pbf_warp.bench.standard_scene) at rest in a tank of its own width
(so the work per frame stays the same frame after frame: a released block soon moves faster than 4 substeps a
frame allow at large sizes, and then each configuration does different work), each at a fixed 4 substeps a
frame (max_substeps = substeps, so the CFL rule cannot give one more work than another):

- ``bare``: water only, nothing written;
- ``materials``: the same particles, the upper half of the block oil (another rest density, viscosity, s_corr
  and surface tension) resting on the water, so the solve takes its multi-material terms;
- ``export``: the bare scene, every frame handed to a UsdExporter writing into a temporary folder.

They are timed in rounds (``--rounds``, default 3): in each round every configuration runs a block of frames in
turn, each round starting with the next one (so that none always follows export's wait for its writers), so that
the load of a shared machine falls on all three alike, and the median block of each (ms per frame) is compared with
the bare one's. A block's time is what the simulating thread spends — Simulator.step and, with export,
UsdExporter.write_frame — plus, for export, the wait at the end of the block until the writers have put every
frame of the block on disk (UsdExporter.flush): so a writer slower than the solver shows as the cost it is, and
no writer is still busy while the next configuration is timed. That wait for the block's last layers is paid once
a block, where a run pays it once at its end, so a short block overstates export's cost per frame: on an H100 at 1M
particles with 8 writers, blocks of 10 frames read +23 to +26 %, blocks of 60 +9.2 to +9.9 % (the simulating
process's CPU time +6.2 to +6.5 % in both). Hence blocks of 60 frames on CUDA by default (one second of animation,
and more frames than the exporter's slots, so a writer slower than the solver would also stall write_frame).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .bench import RADIUS, standard_scene
from .scene import scene_from_dict
from .simulator import Simulator

WARMUP_FRAMES = 3
ROUNDS = 3


def _scene(particle_count: int, materials: bool):
    base = standard_scene(particle_count)
    lo, hi = base.fluids[0].lower, base.fluids[0].upper
    side = hi[1] - lo[1]
    raw = {
        "name": base.name + ("_materials" if materials else ""),
        "description": "standard benchmark block" + (", upper half oil" if materials else ""),
        "simulation": {"fps": 60, "substeps": 4, "max_substeps": 4, "iterations": 4},
        "domain": {"lower": list(base.domain.lower), "upper": [hi[0], base.domain.upper[1], hi[2]]},
        "particles": {"radius": RADIUS},
    }
    if materials:
        # split on a lattice plane (spacing 2r), so the two blocks hold the same particles as the one
        mid = lo[1] + round(side / 2 / (2 * RADIUS)) * 2 * RADIUS
        raw["fluid"] = [{"material": "water", "lower": list(lo), "upper": [hi[0], mid, hi[2]]},
                        {"material": "oil", "lower": [lo[0], mid, lo[2]], "upper": list(hi)}]
    else:
        raw["fluid"] = [{"material": "water", "lower": list(lo), "upper": list(hi)}]
    return scene_from_dict(raw, "bench")


@dataclass
class OverheadResult:
    device: str
    particles: int
    frames: int
    substeps_per_frame: int
    ms_per_frame: dict  # configuration -> median wall ms per frame
    overhead_percent: dict  # configuration -> percent over bare (wall)
    cpu_ms_per_frame: dict  # configuration -> median CPU ms per frame of this process (a shared CPU's load
    # lengthens wall time, not CPU time; the writer processes' CPU time is not in it)
    cpu_overhead_percent: dict
    export_writers: int = 1  # the writer processes of the export configuration (UsdExporter's default)
    rounds: int = ROUNDS  # timed rounds (a block of frames of each configuration in turn)


def run_one(particle_count: int, device, frames: int = 10, writers: int | None = None,
            rounds: int = ROUNDS) -> OverheadResult:
    """writers: the export configuration's writer processes (None: UsdExporter's default); rounds: timed rounds."""
    device = wp.get_device(device)
    sims = {"bare": Simulator(_scene(particle_count, False), device=device),
            "materials": Simulator(_scene(particle_count, True), device=device),
            "export": Simulator(_scene(particle_count, False), device=device)}
    counts = {k: s.particle_count for k, s in sims.items()}
    if len(set(counts.values())) != 1:
        raise RuntimeError(f"the configurations hold different particle counts: {counts}")
    from .usd_export import UsdExporter

    times = {k: [] for k in sims}  # wall ms per frame of each block
    cpu = {k: [] for k in sims}  # this process's CPU ms per frame of each block (all its threads)
    with tempfile.TemporaryDirectory(prefix="pbf-warp-overhead-") as tmp:
        with UsdExporter(Path(tmp) / "overhead.usd", fps=sims["export"].scene.simulation.fps,
                         writers=writers) as exporter:
            names = list(sims)
            for r in range(rounds + 1):  # round 0 warms up (compiles, captures the graphs, starts the writers)
                # each round starts with the next configuration, so none is always the one after export's wait
                for name in names[r % len(names):] + names[: r % len(names)]:
                    sim = sims[name]
                    block = WARMUP_FRAMES if r == 0 else frames
                    wp.synchronize_device(device)
                    t0, c0 = time.perf_counter(), time.process_time()
                    for _ in range(block):
                        sim.step()
                        if name == "export":
                            exporter.write_frame(sim)
                    if name == "export":
                        exporter.flush()
                    wp.synchronize_device(device)
                    if r > 0:
                        times[name].append((time.perf_counter() - t0) / block)
                        cpu[name].append((time.process_time() - c0) / block)
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    med_cpu = {k: 1e3 * float(np.median(v)) for k, v in cpu.items()}
    substeps = {s.substep_history[-1] for s in sims.values()}
    return OverheadResult(
        device=f"{device.alias} ({device.name})",
        particles=counts["bare"],
        frames=frames,
        substeps_per_frame=max(substeps),
        ms_per_frame=med,
        overhead_percent={k: 100.0 * (v / med["bare"] - 1.0) for k, v in med.items() if k != "bare"},
        cpu_ms_per_frame=med_cpu,
        cpu_overhead_percent={k: 100.0 * (v / med_cpu["bare"] - 1.0) for k, v in med_cpu.items() if k != "bare"},
        export_writers=exporter.writers,
        rounds=rounds,
    )


def run(sizes, device, frames: int = 10, as_json: bool = False, writers: int | None = None,
        rounds: int = ROUNDS) -> list[OverheadResult]:
    results = []
    for n in sizes:
        r = run_one(n, device, frames, writers, rounds)
        results.append(r)
        if not as_json:
            ms = r.ms_per_frame
            print(f"{r.particles:>9d} particles  [{r.device}, {r.substeps_per_frame} substeps/frame, median of "
                  f"{r.rounds} rounds of {r.frames} frames each]  bare {ms['bare']:.2f} ms/frame  "
                  f"materials {ms['materials']:.2f} ({r.overhead_percent['materials']:+.1f} %)  "
                  f"export {ms['export']:.2f} ({r.overhead_percent['export']:+.1f} %, {r.export_writers} writer "
                  f"process(es))", flush=True)
            c = r.cpu_ms_per_frame
            print(f"{'':>19}CPU time of this process: bare {c['bare']:.2f} ms/frame  materials {c['materials']:.2f} "
                  f"({r.cpu_overhead_percent['materials']:+.1f} %)  export {c['export']:.2f} "
                  f"({r.cpu_overhead_percent['export']:+.1f} %)", flush=True)
    if as_json:
        print(json.dumps([asdict(r) for r in results], indent=2))
    return results
