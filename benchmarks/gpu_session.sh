#!/usr/bin/env bash
# One GPU session: the CUDA tests, the solver benchmark and the renderer's frame time, in one call.
# Run from the repository root on a machine with a CUDA GPU and pbf-warp importable; writes logs to $OUT (or ./out).
set -uo pipefail
OUT=${OUT:-out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
root=$(pwd)
(cd /tmp && python3 -m pytest -q -rA "$root/tests/test_cuda.py" "$root/tests/test_neighbors.py" "$root/tests/test_render.py" 2>&1 | tail -n 15) | tee "$OUT/pytest_cuda.log"
python3 -m pbf_warp.cli bench --device cuda --sizes "${SIZES:-64k,256k,1M,4M}" 2>&1 | tee "$OUT/bench_cuda.log"
python3 - <<'PY' 2>&1 | tee "$OUT/render_cuda.log"
import time, numpy as np, warp as wp
import pbf_warp as pbf
from pbf_warp.render import Camera, Particles, Renderer, RenderSettings
scene = pbf.load_scene("dam_break", overrides={"particles.radius": 0.0019, "simulation.substeps": 8})
sim = pbf.Simulator(scene, device="cuda")
for _ in range(12):
    sim.step()
lo, hi = scene.domain.lower, scene.domain.upper
r = Renderer(RenderSettings(width=1280, height=720, shading="phong"), device=sim.device)
cam = Camera.framing(lo, hi, aspect=1280 / 720)
parts = Particles(sim.state.particle_x, sim.particle_radius)
for _ in range(3):
    r.render(parts, cam, lo, hi)
wp.synchronize()
t = time.perf_counter()
for _ in range(20):
    img = r.render(parts, cam, lo, hi)
wp.synchronize()
print(f"render 1280x720 phong, {sim.particle_count} particles: {(time.perf_counter() - t) / 20 * 1e3:.1f} ms/frame (image read back each frame)")
PY
python3 -m pbf_warp.cli bench --device cuda --overhead --sizes "${OVERHEAD_SIZES:-1M}" --writers 8 --rounds 3 --frames 60 2>&1 | tee "$OUT/overhead_cuda.log"
python3 benchmarks/neighbor_build.py --device cuda --size 1M 2>&1 | tee "$OUT/neighbor_build_cuda.log"
