"""Variants of the per-substep neighbour search, timed in one process on the standard benchmark block.

    python benchmarks/neighbor_build.py [--device cuda] [--size 1M] [--splits 2,1,1/2,2,2]

A: what SolverPBF does: its cell grid (kernels/grid.py, cells of h) built on x* by a radix sort of cell keys, the
   data gathered into cell order (sort_by_cell), and the lists built by reading the slot ranges of the rows of
   cells within h (consecutive addresses). A 2,1,1 etc.: the same with cells of h/2 along x (h / split an axis).
B: the search before it: a wp.HashGrid (cells of h) built on x* in particle order, the same gather, and the lists
   built by wp.hash_grid_query, each candidate's x* read in particle order and mapped to its slot through slot_of.
C: as B with cells of h/2 (more cells visited, fewer candidate points).
The variants are timed round-robin (5 calls each, 8 rounds), after checking that they give the same lists; on the
CPU the process's CPU time is printed too (other jobs on a shared machine lengthen the wall time, not it).
"""

import argparse
import time

import numpy as np
import warp as wp

import pbf_warp as pbf
from pbf_warp.bench import parse_sizes, standard_scene
from pbf_warp.kernels import pbf as K
from pbf_warp.solver import CellGrid, hash_grid_dims


@wp.kernel
def hash_grid_lists(grid: wp.uint64, x_grid: wp.array(dtype=wp.vec3), slot_of: wp.array(dtype=int),
                    c: K.SolverConstants, offset: int, count: wp.array(dtype=int), index: wp.array2d(dtype=int)):
    """Variant B's list build (the solver's before the cell grid): neighbours from a wp.HashGrid query."""
    s = wp.tid() + offset
    i = wp.hash_grid_point_id(grid, s)
    xi = x_grid[i]
    capacity = index.shape[1]
    n = int(0)
    for j in wp.hash_grid_query(grid, xi, c.h):
        if j != i:
            d = xi - x_grid[j]
            if wp.dot(d, d) < c.h2:
                if n < capacity:
                    index[s, n] = slot_of[j]
                n += 1
    count[s] = n


@wp.kernel
def hash_grid_order(grid: wp.uint64, offset: int, point_id: wp.array(dtype=int)):
    s = wp.tid() + offset
    point_id[s] = wp.hash_grid_point_id(grid, s)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="64k")
    ap.add_argument("--splits", default="2,1,1/2,2,2", help="finer cell grids for variant A, h / split an axis")
    args = ap.parse_args()
    dev = wp.get_device(args.device)
    sim = pbf.Simulator(standard_scene(parse_sizes(args.size)[0]), device=dev)
    s, m = sim.solver, sim.model
    for _ in range(20):  # the benchmark's warm-up: the block has started to fall
        s.step(sim.state, sim.state, sim.dt)
    h, n = m.smoothing_radius, sim.particle_count
    wp.copy(s.x_grid, sim.state.particle_x)
    grids = {}
    for name, cell in (("h", h), ("h/2", 0.5 * h)):
        g = wp.HashGrid(*hash_grid_dims(sim.scene.domain, cell), device=dev)
        g.reserve(n)
        grids[name] = (g, cell)
    point_id = wp.zeros(n, dtype=int, device=dev)
    nb = s.neighbors

    def variant_a(cells=None):
        kept = s.cells
        s.cells = cells or kept
        s._find_neighbors(sim.state)
        s.cells = kept

    def hash_grid(name):
        g, cell = grids[name]
        g.build(s.x_grid, cell)
        s.launch(hash_grid_order, n, [g.id], [point_id])
        s._sort_by_cell(sim.state, point_id)
        s.launch(hash_grid_lists, n, [g.id, s.x_grid, s.slot_of, s.constants], [nb.count, nb.index])

    variants = {"A cell grid, slot ranges": variant_a, "B wp.HashGrid h, query": lambda: hash_grid("h"),
                "C wp.HashGrid h/2, query": lambda: hash_grid("h/2")}
    for text in filter(None, args.splits.split("/")):
        split = tuple(int(k) for k in text.split(","))
        finer = CellGrid(sim.scene.domain, h, n, dev, s.launch, split=split)
        variants[f"A cell grid h/({text})"] = lambda finer=finer: variant_a(finer)
    lists = {}
    for name, f in variants.items():  # each particle's neighbours, as particle indices
        f()
        slot_of = s.slot_of.numpy()
        particle = np.argsort(slot_of)  # slot -> particle
        count = nb.count.numpy()[slot_of]
        index = nb.index.numpy()
        lists[name] = (count, [frozenset(particle[index[slot_of[p], : count[p]]])
                               for p in range(0, n, max(1, n // 4000))])
    ref = lists["A cell grid, slot ranges"]
    for name, (count, sets) in lists.items():
        same = np.array_equal(count, ref[0]) and sets == ref[1]
        print(f"{name}: lists {'the same as A' if same else 'DIFFER from A'}")
    times = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    for _ in range(8):
        for name, f in variants.items():
            wp.synchronize_device(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(5):
                f()
            wp.synchronize_device(dev)
            times[name].append((time.perf_counter() - t0) / 5 * 1e3)
            cpu[name].append((time.process_time() - c0) / 5 * 1e3)
    print(f"{n} particles on {dev.alias} ({dev.name}), {ref[0].mean():.1f} neighbours, grid + sort + lists per substep:")
    for name, t in times.items():
        print(f"  {name:34s} median {np.median(t):8.3f} ms  (min {min(t):.3f}); process CPU time median "
              f"{np.median(cpu[name]):8.3f} ms")


if __name__ == "__main__":
    main()
