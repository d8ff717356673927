"""What materials and export add to a frame: ``pbf-warp bench --overhead``.

Three simulations of a slab of water on the rest lattice (the standard benchmark's spacing 2r, h = 4r and radius)
at rest in a tank of its own footprint, at most SLAB_LAYERS particles deep (so the work per frame stays the same
frame after frame: a released block soon moves faster than 4 substeps a frame allow at large sizes, and a deeper
block does not stay at rest either, see SLAB_LAYERS), each at a fixed 4 substeps a frame (max_substeps =
substeps, so the CFL rule cannot give one more work than another):

- ``bare``: water only, nothing written;
- ``materials``: the same particles, the upper half of the slab oil (another rest density, viscosity, s_corr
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

It also prints where the time goes: each configuration's time in Simulator.step (which ends with the frame's one
synchronisation, so on CUDA it holds the device's time for the frame), and export's time in write_frame (of which
waiting for a free slot) and at the end of a block. Simulator.step returns once the device has finished the frame,
so on CUDA write_frame's work on the host runs while the device waits for the next frame's launch: all of it adds to
the frame, where a longer step for export would mean the device's work itself took longer.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .bench import RADIUS
from .scene import scene_from_dict
from .simulator import Simulator

WARMUP_FRAMES = 3
ROUNDS = 3


# The slab's depth in particles. A block that is deeper at 4 substeps and 4 iterations a frame does not stay at
# rest: the standard benchmark's cube of 1M particles (100 deep) held in a tank of its own width reached an rms
# speed of 3.9 m/s after 80 frames on an H100 (oil and water then mixed: 49 % of the neighbour pairs across the two,
# 0.7 % at frame 3), and on this project's CPU a column 72 deep (24 x 72 x 24) reached 2.5 m/s within 10 frames,
# 60 deep (8 x 60 x 8) 1.4 m/s, while 40 deep stayed below 0.2 m/s (the standard cube of 64k, 40 deep: 0.016 m/s
# after 80 frames). Comparing such frames compares splashing, not the cost of the materials' terms.
SLAB_LAYERS = 32


def _scene(particle_count: int, materials: bool):
    """The slab of about particle_count particles: a cube while that is at most SLAB_LAYERS deep, else SLAB_LAYERS
    deep on a square footprint; with materials its upper half (a whole number of layers) is oil."""
    cube = max(4, int(round(particle_count ** (1.0 / 3.0))))
    layers = min(cube, SLAB_LAYERS)
    across = cube if layers == cube else max(4, int(round((particle_count / layers) ** 0.5)))
    side, depth = across * 2.0 * RADIUS, layers * 2.0 * RADIUS
    raw = {
        "name": f"bench_slab_{across}x{layers}" + ("_materials" if materials else ""),
        "description": "benchmark slab of water at rest" + (", upper half oil" if materials else ""),
        "simulation": {"fps": 60, "substeps": 4, "max_substeps": 4, "iterations": 4},
        # the tank: the slab's footprint, half as tall again as the slab
        "domain": {"lower": [0.0, 0.0, 0.0], "upper": [side, 1.5 * depth, side]},
        "particles": {"radius": RADIUS},
    }
    if materials:
        mid = (layers // 2) * 2.0 * RADIUS  # on a lattice plane, so the two blocks hold the particles of the one
        raw["fluid"] = [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [side, mid, side]},
                        {"material": "oil", "lower": [0.0, mid, 0.0], "upper": [side, depth, side]}]
    else:
        raw["fluid"] = [{"material": "water", "lower": [0.0, 0.0, 0.0], "upper": [side, depth, side]}]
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
    # configuration -> rms particle speed [m/s] after the last round: the slab should have stayed at rest (a few
    # cm/s), else the configurations did different work
    rms_speed: dict | None = None
    # configuration -> median wall ms per frame in Simulator.step (which ends with the frame's one synchronisation,
    # so on CUDA it holds the device's time for the frame)
    step_ms_per_frame: dict | None = None
    # where the export configuration's time beyond its steps goes, median wall ms per frame of each part:
    # "write_frame" (UsdExporter.write_frame, on the simulating thread between two steps, while a CUDA device has
    # no work queued), "slot_wait" (the part of write_frame spent waiting for a free slot: the writers behind) and
    # "end_wait" (UsdExporter.flush at the end of the block, for the block's last layers: paid once a block, where a
    # run pays it once)
    export_parts_ms: dict | None = None


def _median_ms(per_block: dict) -> dict:
    """name -> the median of its blocks' seconds per frame, in ms."""
    return {k: 1e3 * float(np.median(v)) for k, v in per_block.items()}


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
    steps = {k: [] for k in sims}  # wall ms per frame in Simulator.step of each block
    parts = {k: [] for k in ("write_frame", "slot_wait", "end_wait")}  # the export configuration's, each block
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
                    in_step = in_write = 0.0
                    slot_wait0 = exporter.timings.wait
                    t0, c0 = time.perf_counter(), time.process_time()
                    for _ in range(block):
                        ta = time.perf_counter()
                        sim.step()
                        tb = time.perf_counter()
                        in_step += tb - ta
                        if name == "export":
                            exporter.write_frame(sim)
                            in_write += time.perf_counter() - tb
                    tc = time.perf_counter()
                    if name == "export":
                        exporter.flush()
                    wp.synchronize_device(device)
                    if r > 0:
                        t1 = time.perf_counter()
                        times[name].append((t1 - t0) / block)
                        cpu[name].append((time.process_time() - c0) / block)
                        steps[name].append(in_step / block)
                        if name == "export":
                            parts["write_frame"].append(in_write / block)
                            parts["slot_wait"].append((exporter.timings.wait - slot_wait0) / block)
                            parts["end_wait"].append((t1 - tc) / block)
    med, med_cpu = _median_ms(times), _median_ms(cpu)
    substeps = {s.substep_history[-1] for s in sims.values()}
    rms = {k: float(np.sqrt((s.velocities() ** 2).sum(axis=1).mean())) for k, s in sims.items()}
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
        rms_speed=rms,
        step_ms_per_frame=_median_ms(steps),
        export_parts_ms=_median_ms(parts),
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
            s, e = r.step_ms_per_frame, r.export_parts_ms
            print(f"{'':>19}in Simulator.step: bare {s['bare']:.2f} ms/frame  materials {s['materials']:.2f}  export "
                  f"{s['export']:.2f}; export's write_frame {e['write_frame']:.2f} (of which waiting for a slot "
                  f"{e['slot_wait']:.2f}), the wait at a block's end for its last layers {e['end_wait']:.2f}",
                  flush=True)
            v = r.rms_speed
            print(f"{'':>19}rms speed at the end (the slab at rest: a few cm/s): bare {v['bare']:.3f} m/s  materials "
                  f"{v['materials']:.3f}  export {v['export']:.3f}", flush=True)
    if as_json:
        print(json.dumps([asdict(r) for r in results], indent=2))
    return results
