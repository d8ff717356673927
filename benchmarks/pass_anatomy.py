"""Where a neighbour pass spends its time: the lambda pass against stripped-down copies of its loop.

    python benchmarks/pass_anatomy.py [--device cuda] [--size 1M] [--block-dims 64,128,256,512]

On the standard benchmark block (pbf_warp.bench) after 20 substeps, with the solver's own neighbour lists and
slot-ordered data, it times (CUDA: events around 20 launches each, round-robin, best of 5 rounds):

  count     the loop over the list, reading only the neighbour indices (their sum, so it is not optimised away)
  gather    + reading x*_j of every neighbour (the sum of positions)
  distance  + the distance test and poly6 density
  gradient  + the spiky gradients and their sums (lambda's loop without the mass terms and the boundary)
  boundary  the boundary term alone (boundary_density, once per particle, no neighbours)
  lambda    the solver's compute_lambda (density, spiky gradients, the boundary term, lambda)
  lambda[several]  the same pass compiled for several materials (kernels/pbf.py neighbor_passes(True)), on this
            one-material block: what the mass terms cost
  delta     the solver's compute_delta_and_collide (the scorr pass of an iteration, grad phi from lambda's; on the
            CPU each pair's gradient factor from lambda's too)
  lambda[no factors], delta[no factors]  (CPU) the same two passes as CUDA compiles them: delta p takes a square
            root and a division per pair instead of reading lambda's factor

With --variants, also the same loops with other memory access, and (CUDA) the solver's kernels built with other
options:

  gradient[while]     `gradient` with the solver's while loop (kernels/pbf.py NEIGHBOR_LOOP), the reference for:
  gradient[vec4]      positions stored as vec4 (one 16-byte load a neighbour instead of three 4-byte ones)
  gradient[prefetch]  the next neighbour's index read before this one's arithmetic
  delta[separate], delta[vec4]  delta p for one material reading x*_j and lambda_j from two arrays / one vec4
  NAME[fast], NAME[regN], NAME[fast+regN], NAME[fast+regN+lean]  (CUDA) lambda, delta p and lambda[several] with
            fast math, at most N registers a thread, and Warp's lean launches (no grid-stride loop)
  NAME[-ffast-math], NAME[-O3]  (CPU) the same with those CPU compiler options

On an H100 at 1M particles the vec4 and prefetch variants were within 4 % of their references (gradient 0.145 ms,
vec4 0.151, prefetch 0.140; delta 0.248 / 0.244): the passes do not wait on the number of loads.

The differences tell the cost of the index stream, of the gathers, and of the arithmetic.
"""

import argparse
import time

import warp as wp

import pbf_warp as pbf
from pbf_warp.bench import parse_sizes, standard_scene
from pbf_warp.kernels import pbf as K
from pbf_warp.kernels.boundary import Boundary, boundary_density, boundary_density_gated, project_collisions
from pbf_warp.kernels.sph import poly6, spiky_grad


@wp.kernel
def loop_count(nb: K.Neighbors, offset: int, out: wp.array(dtype=float)):
    i = wp.tid() + offset
    acc = int(0)
    for k in range(K.neighbor_count(nb, i)):
        acc += nb.index[i, k]
    out[i] = float(acc)


@wp.kernel
def loop_gather(nb: K.Neighbors, x: wp.array(dtype=wp.vec3), offset: int, out: wp.array(dtype=float)):
    i = wp.tid() + offset
    acc = wp.vec3(0.0)
    for k in range(K.neighbor_count(nb, i)):
        acc += x[nb.index[i, k]]
    out[i] = acc[0] + acc[1] + acc[2]


@wp.kernel
def loop_density(nb: K.Neighbors, x: wp.array(dtype=wp.vec3), c: K.SolverConstants, offset: int,
                 out: wp.array(dtype=float)):
    i = wp.tid() + offset
    xi = x[i]
    rho = float(0.0)
    for k in range(K.neighbor_count(nb, i)):
        d = xi - x[nb.index[i, k]]
        r2 = wp.dot(d, d)
        if r2 < c.h2:
            rho += poly6(r2, c.h2, c.poly6_coef)
    out[i] = rho


@wp.kernel
def loop_gradient(nb: K.Neighbors, x: wp.array(dtype=wp.vec3), c: K.SolverConstants, offset: int,
                  out: wp.array(dtype=float)):
    i = wp.tid() + offset
    xi = x[i]
    rho = float(0.0)
    grad_i = wp.vec3(0.0)
    sum_grad2 = float(0.0)
    for k in range(K.neighbor_count(nb, i)):
        d = xi - x[nb.index[i, k]]
        r2 = wp.dot(d, d)
        if r2 < c.h2:
            rho += poly6(r2, c.h2, c.poly6_coef)
            g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
            grad_i += g
            sum_grad2 += wp.dot(g, g)
    out[i] = rho / (sum_grad2 + wp.dot(grad_i, grad_i) + c.relaxation)


def gradient_loop(load: str):
    """loop_gradient with the solver's while loop (kernels/pbf.py NEIGHBOR_LOOP), x*_j read as `load` says: "vec3"
    (the reference), "vec4" (positions stored as vec4, one 16-byte load a neighbour instead of three 4-byte ones) or
    "prefetch" (the next neighbour's index read before this one's arithmetic, software pipelining)."""

    @wp.kernel(module="unique", enable_backward=False)
    def loop(nb: K.Neighbors, x: wp.array(dtype=wp.vec3), x4: wp.array(dtype=wp.vec4), c: K.SolverConstants,
             offset: int, out: wp.array(dtype=float)):
        i = wp.tid() + offset
        xi = x[i]
        rho = float(0.0)
        grad_i = wp.vec3(0.0)
        sum_grad2 = float(0.0)
        count_i = K.neighbor_count(nb, i)
        j_next = int(0)
        if wp.static(load == "prefetch"):
            if count_i > 0:
                j_next = nb.index[i, 0]
        k = int(0)
        while k < count_i:
            j = int(0)
            if wp.static(load == "prefetch"):
                j = j_next
                if k + 1 < count_i:
                    j_next = nb.index[i, k + 1]
            else:
                j = nb.index[i, k]
            k += 1
            xj = wp.vec3(0.0)
            if wp.static(load == "vec4"):
                q = x4[j]
                xj = wp.vec3(q[0], q[1], q[2])
            else:
                xj = x[j]
            d = xi - xj
            r2 = wp.dot(d, d)
            if r2 < c.h2:
                rho += poly6(r2, c.h2, c.poly6_coef)
                g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
                grad_i += g
                sum_grad2 += wp.dot(g, g)
        out[i] = rho / (sum_grad2 + wp.dot(grad_i, grad_i) + c.relaxation)

    return loop


@wp.func
def _delta_one_material(nb: K.Neighbors, i: int, xi: wp.vec3, lam_i: float, x4: wp.array(dtype=wp.vec4),
                        x: wp.array(dtype=wp.vec3), lam: wp.array(dtype=float), packed: int, p: K.Particles,
                        c: K.SolverConstants):
    """The one-material pressure pair sum of compute_delta_and_collide, reading x*_j and lambda_j from one vec4
    (packed = 1) or from two arrays (packed = 0)."""
    mat_i = p.material[i]
    k_i = p.scorr_k[mat_i]
    n_i = p.scorr_n[mat_i]
    inv_wq_i = p.scorr_inv_wq[mat_i]
    rest_i = p.scorr_rest[mat_i]
    contact = 2.0 * c.radius
    dp = wp.vec3(0.0)
    count_i = K.neighbor_count(nb, i)
    k = int(0)
    while k < count_i:
        j = nb.index[i, k]
        k += 1
        xj = wp.vec3(0.0)
        lam_j = float(0.0)
        if packed != 0:
            xj4 = x4[j]
            xj = wp.vec3(xj4[0], xj4[1], xj4[2])
            lam_j = xj4[3]
        else:
            xj = x[j]
            lam_j = lam[j]
        d = xi - xj
        r2 = wp.dot(d, d)
        if r2 < c.h2:
            s_corr = float(0.0)
            if r2 < contact * contact:
                w = poly6(r2, c.h2, c.poly6_coef)
                s_corr = -k_i * wp.max(K.scorr_power(w * inv_wq_i, n_i) - rest_i, 0.0)
            g = spiky_grad(d, wp.sqrt(r2), c.h, c.spiky_coef)
            dp += g * (lam_i + lam_j + s_corr)
    return dp * (p.mass[i] / p.rest_density[mat_i])


def delta_loop(packed: bool):
    """compute_delta_and_collide for one material, grad phi from lambda's pass, reading (x*_j, lambda_j) as one vec4
    a neighbour (packed) or from two arrays (not: the reference)."""

    @wp.kernel(module="unique", enable_backward=False)
    def delta(nb: K.Neighbors, x: wp.array(dtype=wp.vec3), x_pred: wp.array(dtype=wp.vec3),
              lam: wp.array(dtype=float), x4: wp.array(dtype=wp.vec4), wall_grad: wp.array(dtype=wp.vec3),
              p: K.Particles, boundary: Boundary, c: K.SolverConstants, offset: int,
              x_out: wp.array(dtype=wp.vec3)):
        i = wp.tid() + offset
        xi = x_pred[i]
        lam_i = lam[i]
        if wp.static(packed):
            xl = x4[i]
            xi = wp.vec3(xl[0], xl[1], xl[2])
            lam_i = xl[3]
        dp = _delta_one_material(nb, i, xi, lam_i, x4, x_pred, lam, wp.static(1 if packed else 0), p, c)
        dp = dp + wall_grad[i] * lam_i
        x_out[i] = project_collisions(xi + dp * c.over_relaxation, x[i], boundary, c.radius)

    return delta


@wp.kernel
def pack_vec4(x: wp.array(dtype=wp.vec3), w: wp.array(dtype=float), offset: int, out: wp.array(dtype=wp.vec4)):
    i = wp.tid() + offset
    out[i] = wp.vec4(x[i][0], x[i][1], x[i][2], w[i])


def boundary_only(gated: bool):
    """The boundary term alone, in the form the device's passes take (kernels/boundary.py BOUNDARY_CALLS)."""
    density = boundary_density_gated if gated else boundary_density

    @wp.kernel(module="unique", enable_backward=False)
    def boundary_term(x: wp.array(dtype=wp.vec3), boundary: Boundary, c: K.SolverConstants, offset: int,
                      out: wp.array(dtype=float)):
        i = wp.tid() + offset
        phi, gphi = density(x[i], boundary, c.h)
        out[i] = phi + gphi[0] + gphi[1] + gphi[2]

    return boundary_term


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="64k")
    ap.add_argument("--block-dims", default="256", help="CUDA block sizes to try, e.g. 64,128,256,512")
    ap.add_argument("--fast-math", action="store_true", help="compile the kernels with fast math")
    ap.add_argument("--variants", action="store_true",
                    help="CUDA: also lambda and delta p compiled with fast math and/or a register cap")
    args = ap.parse_args()
    if args.fast_math:
        import pbf_warp.kernels.boundary as KB
        import pbf_warp.kernels.sph as KS

        for mod in (K, KB, KS, __name__):
            wp.set_module_options({"fast_math": True}, module=mod)
    dev = wp.get_device(args.device)
    sim = pbf.Simulator(standard_scene(parse_sizes(args.size)[0]), device=dev)
    s, m, n = sim.solver, sim.model, sim.particle_count
    for _ in range(20):
        s.step(sim.state, sim.state, sim.dt)
    s._predict(sim.state, sim.dt)
    s._find_neighbors(sim.state)
    out = wp.zeros(n, dtype=float, device=dev)
    wall = wp.zeros(n, dtype=wp.vec3, device=dev)  # lambda's grad phi for delta p (the solver's aliases x_grid)
    c = s.constants
    x4 = wp.zeros(n, dtype=wp.vec4, device=dev)  # (x*, lambda) packed, for the vec4 variants
    wp.launch(pack_vec4, n, [s.x_pred, s.lam, 0], [x4], device=dev)
    several = K.SEVERAL_MATERIALS if dev.is_cuda else K.SEVERAL_MATERIALS_CPU
    s.neighbors.mixed.fill_(1)
    # lambda[several]: every particle evaluates the terms between materials
    lam_mass = wp.zeros(n, dtype=float, device=dev)  # and writes m lambda (the solver's is empty for one material)
    passes = {
        "count": (loop_count, [s.neighbors], [out]),
        "gather": (loop_gather, [s.neighbors, s.x_pred], [out]),
        "distance": (loop_density, [s.neighbors, s.x_pred, c], [out]),
        "gradient": (loop_gradient, [s.neighbors, s.x_pred, c], [out]),
        "boundary": (boundary_only(not dev.is_cuda), [s.x_pred, m.boundary, c], [out]),
        "lambda": (s.passes.compute_lambda, [s.neighbors, s.x_pred, s.particles, m.boundary, c, 0],
                   [s.volume_solve, s.lam, s.lam_acc_s, wall, s.lam_mass]),
        "lambda[several]": (several.compute_lambda, [s.neighbors, s.x_pred, s.particles, m.boundary, c, 0],
                            [s.volume_solve, s.lam, s.lam_acc_s, wall, lam_mass]),
        "delta": (s.passes.compute_delta_and_collide, [s.neighbors, s.x_start, s.x_pred, s.lam, s.lam_mass, wall,
                                                       s.particles,
                                                       m.boundary, c, 1.0, 1], [s.x_iter]),
    }
    if not dev.is_cuda:  # the CPU's passes keep lambda's pair factors for delta p; these two do not
        passes["lambda[no factors]"] = (K.ONE_MATERIAL.compute_lambda, *passes["lambda"][1:])
        passes["delta[no factors]"] = (K.ONE_MATERIAL.compute_delta_and_collide, *passes["delta"][1:])
    if args.variants:
        # the same loops with other memory access: positions as vec4, the next index read ahead, (x*, lambda) as vec4
        for tag, load in (("while", "vec3"), ("vec4", "vec4"), ("prefetch", "prefetch")):
            passes[f"gradient[{tag}]"] = (gradient_loop(load), [s.neighbors, s.x_pred, x4, c], [out])
        delta_in = [s.neighbors, s.x_start, s.x_pred, s.lam, x4, wall, s.particles, m.boundary, c]
        passes["delta[separate]"] = (delta_loop(False), delta_in, [s.x_iter])
        passes["delta[vec4]"] = (delta_loop(True), delta_in, [s.x_iter])
    if args.variants and not dev.is_cuda:
        flags = wp.config.cpu_compiler_flags
        for tag, opts in (("-ffast-math", {"cpu_compiler_flags": flags + " -ffast-math"}),
                          ("-O3", {"optimization_level": 3})):
            for name in ("lambda", "delta", "lambda[several]"):
                kernel, inputs, outputs = passes[name]
                variant = wp.kernel(kernel.func, module="unique", enable_backward=False, module_options=opts)
                passes[f"{name}[{tag}]"] = (variant, inputs, outputs)
    if args.variants and dev.is_cuda:
        # the solver's two heaviest kernels compiled with other options, each in a module of its own
        for tag, opts in (("fast", {"module_options": {"fast_math": True}}), ("reg64", {"cuda_max_registers": 64}),
                          ("fast+reg64", {"module_options": {"fast_math": True}, "cuda_max_registers": 64}),
                          ("fast+reg56", {"module_options": {"fast_math": True}, "cuda_max_registers": 56}),
                          ("fast+reg48", {"module_options": {"fast_math": True}, "cuda_max_registers": 48}),
                          ("fast+reg40", {"module_options": {"fast_math": True}, "cuda_max_registers": 40}),
                          ("fast+reg32+lean", {"module_options": {"fast_math": True}, "cuda_max_registers": 32,
                                               "grid_stride": False}),
                          ("fast+reg48+lean", {"module_options": {"fast_math": True}, "cuda_max_registers": 48,
                                               "grid_stride": False}),
                          ("fast+reg40+lean", {"module_options": {"fast_math": True}, "cuda_max_registers": 40,
                                               "grid_stride": False})):
            for name in ("lambda", "delta", "lambda[several]"):
                kernel, inputs, outputs = passes[name]
                variant = wp.kernel(kernel.func, module="unique", enable_backward=False, **opts)
                passes[f"{name}[{tag}]"] = (variant, inputs, outputs)
    block_dims = [int(b) for b in args.block_dims.split(",")] if dev.is_cuda else [0]
    # the neighbour search's three parts, each timed alone
    search = {
        "cell grid build": lambda: s.cells.build(s.x_grid, n),
        "sort_by_cell": lambda: s._sort_by_cell(sim.state, s.cells.point_id),
        "build_neighbors": lambda: s.launch(s.build_neighbors, n, [s.cells.grid, s.x_pred, c, int(not dev.is_cuda)],
                                            [s.neighbors.count, s.neighbors.index]),
    }
    reps = 20 if dev.is_cuda else 2
    best = {}
    for _ in range(5):
        for bd in block_dims:
            for name, (kernel, inputs, outputs) in passes.items():
                kw = {"block_dim": bd} if bd else {}
                wp.launch(kernel, n, [*inputs, 0], outputs, device=dev, **kw)  # compiled, warm
                wp.synchronize_device(dev)
                t = time.perf_counter()
                for _ in range(reps):
                    wp.launch(kernel, n, [*inputs, 0], outputs, device=dev, **kw)
                wp.synchronize_device(dev)
                ms = 1e3 * (time.perf_counter() - t) / reps
                key = (bd, name)
                best[key] = min(best.get(key, float("inf")), ms)
    for _ in range(5):
        for name, fn in search.items():
            fn()
            wp.synchronize_device(dev)
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            wp.synchronize_device(dev)
            key = (0, name)
            best[key] = min(best.get(key, float("inf")), 1e3 * (time.perf_counter() - t) / reps)
    mean_nb = float(s.neighbors.count.numpy().mean())
    print(f"{n} particles, {mean_nb:.1f} neighbours, {dev.alias} ({dev.name}); ms per launch, best of 5 rounds")
    for bd in block_dims:
        row = "\n    ".join(f"{name} {best[(bd, name)]:.3f}" for name in passes)
        print(f"  block {bd or '-'}:\n    {row}")
    print("  neighbour search: " + "  ".join(f"{name} {best[(0, name)]:.3f}" for name in search))


if __name__ == "__main__":
    main()
