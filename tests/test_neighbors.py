"""The hash-grid neighbour search equals brute force, including points exactly on cell borders."""

import numpy as np
import pytest
import warp as wp

from helpers import CUDA, init_warp
from pbf_warp.kernels.pbf import count_neighbors

init_warp()

MAX_LIST = 256


@wp.kernel
def _neighbor_lists(grid: wp.uint64, x: wp.array(dtype=wp.vec3), radius: float, lists: wp.array2d(dtype=int)):
    # the same query-and-filter loop the solver kernels use, writing the neighbour set out
    i = wp.tid()
    n = int(0)
    for j in wp.hash_grid_query(grid, x[i], radius):
        if j != i:
            d = x[i] - x[j]
            if wp.dot(d, d) < radius * radius:
                if n < MAX_LIST:
                    lists[i, n] = j
                n += 1


def _point_sets():
    rng = np.random.default_rng(7)
    h = 0.05
    random = rng.uniform(0.0, 0.5, size=(1500, 3))
    # points exactly on cell borders (multiples of the cell size h), and points about h away from them
    k = rng.integers(0, 10, size=(600, 3)).astype(np.float64)
    borders = k * h
    near = borders + rng.choice([-1, 0, 1], size=(600, 3)) * h * rng.uniform(0.99, 1.01, size=(600, 1))
    lattice = np.stack(np.meshgrid(*[np.arange(8) * 0.5 * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    return h, {"random": random, "cell_borders": np.concatenate([borders, near]), "lattice": lattice}


@pytest.mark.parametrize("device", ["cpu"] + (["cuda:0"] if CUDA else []))
@pytest.mark.parametrize("case", ["random", "cell_borders", "lattice"])
def test_hash_grid_equals_brute_force(device, case):
    h, sets = _point_sets()
    x = sets[case].astype(np.float32)
    n = len(x)
    d = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=-1)
    inside = (d < h) & ~np.eye(n, dtype=bool)
    # pairs within float32 rounding of |d| = h are ties that either answer may decide (W(h) = 0 there)
    tie = np.abs(d - h) < 1e-5 * h
    xs = wp.array(x, dtype=wp.vec3, device=device)
    grid = wp.HashGrid(16, 16, 16, device=device)
    grid.reserve(n)
    grid.build(xs, h)
    lists = wp.full((n, MAX_LIST), -1, dtype=int, device=device)
    count = wp.zeros(n, dtype=int, device=device)
    wp.launch(_neighbor_lists, n, [grid.id, xs, h, lists], device=device)
    wp.launch(count_neighbors, n, [grid.id, xs, h], [count], device=device)
    found = np.zeros((n, n), dtype=bool)
    li = lists.numpy()
    rows, cols = np.nonzero(li >= 0)
    found[rows, li[rows, cols]] = True
    assert np.array_equal(count.numpy(), found.sum(1))
    assert found.sum(1).max() < MAX_LIST
    wrong = (found != inside) & ~tie
    assert not wrong.any(), f"{wrong.sum()} pairs differ from brute force"
    if case != "random":
        assert tie.any()  # the border and lattice cases really have pairs at the cutoff


def _domain(lower, upper):
    from types import SimpleNamespace

    return SimpleNamespace(lower=tuple(lower), upper=tuple(upper))


def _cell_grid_cases():
    rng = np.random.default_rng(11)
    h = 0.05
    cases = {}
    box = _domain((0.0, 0.0, 0.0), (0.5, 0.5, 0.5))
    _, sets = _point_sets()
    for name, x in sets.items():
        cases[name] = (box, x)
    # predicted positions a little outside the domain (x* before the collision projection), on every side
    inside = rng.uniform(0.0, 0.5, size=(1200, 3))
    out = rng.uniform(-0.9 * h, 0.9 * h, size=(300, 3)) + rng.choice([0.0, 0.5], size=(300, 3))
    cases["outside"] = (box, np.concatenate([inside, out]))
    # an axis longer than 128 cells, which wraps around like a hash grid, and a domain thinner than a cell
    cases["wrapping"] = (_domain((0.0, 0.0, 0.0), (8.0, 0.2, 0.2)), rng.uniform((0, 0, 0), (8.0, 0.2, 0.2), (2500, 3)))
    cases["thin"] = (_domain((0.0, 0.0, 0.0), (0.5, 0.03, 0.5)), rng.uniform((0, 0, 0), (0.5, 0.03, 0.5), (1500, 3)))
    return h, cases


def _solver_lists(cells, x_sorted, c, count, capacity, dev):
    """The lists of the first `count` slots from every build the solver may run (kernels/pbf.py build_neighbors with
    and without its branchless loop, and on the CPU build_neighbors_native): yields (label, counts, lists) as numpy
    arrays. Each row is written through a view one entry shorter than the row beneath it, and that last entry must
    stay untouched: a build writing one entry past a list's capacity would otherwise go unseen (on the CPU the next
    row's first entry, written after it, hides it)."""
    from pbf_warp.kernels import pbf as K

    builds = [("build_neighbors", K.build_neighbors, 0), ("build_neighbors, branchless", K.build_neighbors, 1)]
    if dev.is_cpu:
        builds.append(("build_neighbors_native", K.build_neighbors_native, 1))
    for label, build, branchless in builds:
        counts = wp.zeros(count, dtype=int, device=dev)
        padded = wp.full((count, capacity + 1), -1, dtype=int, device=dev)
        wp.launch(build, count, [cells.grid, x_sorted, c, branchless, 0], [counts, padded[:, :capacity]], device=dev)
        rows = padded.numpy()
        assert (rows[:, capacity] == -1).all(), f"{label}: written past the list's capacity"
        yield label, counts.numpy(), rows[:, :capacity]


@pytest.mark.parametrize("device", ["cpu"] + (["cuda:0"] if CUDA else []))
@pytest.mark.parametrize("case", ["random", "cell_borders", "lattice", "outside", "wrapping", "thin"])
@pytest.mark.parametrize("split", [(1, 1, 1), (2, 1, 1), (2, 3, 2)])
def test_solver_cell_grid_lists_equal_brute_force(device, case, split):
    """The solver's own search (solver.CellGrid, kernels/pbf.py build_neighbors, both of its loops, and on the CPU
    build_neighbors_native) finds exactly the pairs closer than h, whatever the domain: wrapping axes, thin domains,
    points outside it, cells of h and finer ones."""
    from pbf_warp.kernels import pbf as K
    from pbf_warp.launch import Launcher
    from pbf_warp.solver import CellGrid, hash_grid_dims

    h, cases = _cell_grid_cases()
    domain, x = cases[case]
    x = x.astype(np.float32)
    n = len(x)
    if case == "wrapping":
        assert hash_grid_dims(domain, h)[0] == 128 and 8.0 > 128 * h  # the x axis really wraps
    d = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=-1)
    inside = (d < h) & ~np.eye(n, dtype=bool)
    tie = np.abs(d - h) < 1e-5 * h
    dev = wp.get_device(device)
    cells = CellGrid(domain, h, n, dev, Launcher(dev, 2), split=split)
    xs = wp.array(x, dtype=wp.vec3, device=dev)
    c = K.SolverConstants()
    c.h, c.h2 = h, h * h
    # all points, then fewer than the grid holds room for (a distributed rank's active count): the cells emptied
    # since the first build keep stale table entries, which must not be read
    for count in (n, 2 * n // 3):
        cells.build(xs, count)
        point_id = cells.point_id.numpy()[:count]
        assert sorted(point_id) == list(range(count))
        # beyond the active slots, stale data as a rank's solver holds it: the dropped points, near the others
        x_sorted = wp.array(np.concatenate([x[point_id], x[count:]]), dtype=wp.vec3, device=dev)
        want, ties = inside[:count, :count], tie[:count, :count]
        for label, cnt, idx in _solver_lists(cells, x_sorted, c, count, MAX_LIST, dev):
            assert cnt.max() < MAX_LIST
            found = np.zeros((count, count), dtype=bool)
            for s in range(count):
                row = idx[s, : cnt[s]]
                assert row.min(initial=0) >= 0 and row.max(initial=0) < count  # slots of this build only
                assert len(set(row)) == cnt[s]  # no pair twice (cells visited once each)
                found[point_id[s], point_id[row]] = True
            wrong = (found != want) & ~ties
            assert not wrong.any(), f"count {count}, {label}: {wrong.sum()} pairs differ from brute force"


@pytest.mark.parametrize("device", ["cpu"] + (["cuda:0"] if CUDA else []))
def test_solver_lists_past_their_capacity_keep_the_true_count(device):
    """A list shorter than a particle's neighbours holds neighbours only, and its count is the true one (so the
    overflow is counted and reported, pbf_warp/solver.py neighbor_overflow, never dropped unseen)."""
    from pbf_warp.kernels import pbf as K
    from pbf_warp.launch import Launcher
    from pbf_warp.solver import CellGrid

    h, cases = _cell_grid_cases()
    domain, x = cases["random"]
    x = x.astype(np.float32)
    n, capacity = len(x), 4
    d = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=-1)
    tie = np.abs(d - h) < 1e-5 * h
    inside = (d < h) & ~np.eye(n, dtype=bool)
    dev = wp.get_device(device)
    cells = CellGrid(domain, h, n, dev, Launcher(dev, 2))
    xs = wp.array(x, dtype=wp.vec3, device=dev)
    c = K.SolverConstants()
    c.h, c.h2 = h, h * h
    cells.build(xs, n)
    point_id = cells.point_id.numpy()[:n]
    x_sorted = wp.array(x[point_id], dtype=wp.vec3, device=dev)
    true_count = inside.sum(axis=1)[point_id]
    sure = ~tie.any(axis=1)[point_id]  # no pair within rounding of h
    assert (true_count[sure] > capacity).mean() > 0.5  # most lists overflow
    for label, cnt, idx in _solver_lists(cells, x_sorted, c, n, capacity, dev):
        assert np.array_equal(cnt[sure], true_count[sure]), label
        for s in range(n):
            row = idx[s, : min(cnt[s], capacity)]
            assert len(set(row)) == len(row) and (inside | tie)[point_id[s], point_id[row]].all()  # neighbours only
