"""``pbf-warp run --distributed``: the run command under MPI (``mpiexec -n P pbf-warp run SCENE --distributed``).

Every rank runs :func:`run_distributed`; rank 0 checks the output, writes the stage (pbf_warp.distributed) and
prints. Bad input is one line and exit 2 on rank 0 (the other ranks leave quietly with 2), as in pbf_warp.cli.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .cli import (EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, BadInput, _parse_overrides, _resume_target, _StopOnSignals,
                  check_output_path, substep_summary)


def run_distributed(args) -> int:
    """``run --distributed``: every rank runs this; rank 0 checks the output, writes the stage and prints."""
    from .distributed import DistributedError, DistributedSimulator, import_mpi
    from .scene import SceneError, load_scene
    from .simulator import DeviceError, DivergenceError
    from .usd_export import ExportError, flattened_path, frames_dir

    from . import checkpoint

    if args.preview is not None:
        raise BadInput("--distributed: --preview is not supported in a distributed run")
    if args.device not in ("cpu", "cuda"):
        raise BadInput(f"--device {args.device}: with --distributed use 'cpu' or 'cuda' (rank k of a node takes "
                       "cuda:k)")
    try:
        comm = import_mpi().COMM_WORLD
    except DistributedError as e:
        raise BadInput(str(e)) from None
    root = comm.Get_rank() == 0
    try:
        data = None
        if args.resume is not None:  # the stage and its checkpoint are rank 0's, which sends the checkpoint to all
            problem = loaded = None
            if root:
                try:
                    loaded = _resume_target(args)
                except (BadInput, SceneError) as e:
                    problem = str(e)
            problem, loaded = comm.bcast((problem, loaded), root=0)
            if problem:
                raise BadInput(problem)
            out, scene, data, end, every = loaded
        else:
            if args.scene is None:
                raise BadInput("run: give a SCENE, or --resume STAGE (see 'pbf-warp run --help')")
            scene = load_scene(args.scene, overrides=_parse_overrides(args.overrides))
            out = Path(args.out) if args.out else Path("out") / f"{scene.name}.usd"
            if out.suffix not in (".usd", ".usda", ".usdc"):
                raise BadInput(f"--out {out}: expected a .usd, .usda or .usdc file")
            problem = None
            if root:  # the output is rank 0's; its verdict goes to every rank
                try:
                    check_output_path(out, args.force, also=(frames_dir(out),) + ((flattened_path(out),) if args.flatten
                                                                                   else ()))
                except BadInput as e:
                    problem = str(e)
            problem = comm.bcast(problem, root=0)
            if problem:
                raise BadInput(problem)
            end = scene.simulation.frames if args.frames is None else args.frames
            every = args.checkpoint_every
        sim = DistributedSimulator(scene, args.device, mpi_cuda=args.mpi_cuda)
        if data is not None:
            checkpoint.restore(sim, data)  # collective: every rank takes its particles
        elif root:
            checkpoint.checkpoint_path(out).unlink(missing_ok=True)  # a stale one of an earlier run (--force)
    except (BadInput, SceneError, DeviceError, DistributedError) as e:
        if not root:  # every rank meets the same error; one line is enough
            return EXIT_BAD_INPUT
        raise BadInput(str(e)) from None
    if root and not args.quiet:
        what = f"from frame {sim.frame} to {end}" if data is not None else f"{end} frames"
        print(f"{scene.name}: {sim.particle_count} particles on {sim.size} ranks ({args.device}, MPI buffers "
              f"{sim.transfer.name}), {what} -> {out}", file=sys.stderr)
    start = sim.frame

    def save(s):  # rank 0, from the particles gathered there
        checkpoint.save(s, checkpoint.checkpoint_path(out), end_frame=end, every=every)

    def on_frame(s):
        if root and every and s.frame > start and s.frame % every == 0:
            save(s)

    with _StopOnSignals() as stop:
        try:
            sim.run(frames=end - start, output=out, progress=root and not args.quiet, resume=data is not None,
                    stop=stop, writers=args.writers, on_frame=on_frame)
        except DivergenceError as e:  # raised on every rank (the flag is reduced over all)
            if root:
                print(f"error: {e}", file=sys.stderr)
            return EXIT_FAILED
        except ExportError as e:  # rank 0 alone: the others wait in the next exchange, so end them all
            print(f"error: {out}: writing the stage failed after frame {sim.frame}: {e}", file=sys.stderr, flush=True)
            comm.Abort(EXIT_FAILED)
        if root and every and (sim.frame % every != 0 or sim.frame == 0):
            save(sim)  # where the run ended or was stopped
        summary = sim.timing_summary()
        if root and not args.quiet:
            if sim.substep_history:
                print(substep_summary(sim), file=sys.stderr)
            t = sim.export_timings
            print(summary + (f"; stage write {t.write:.2f} s in the writer thread" if t else ""), file=sys.stderr)
        if stop():
            import signal

            if root:
                hint = (f"; continue with: mpiexec -n {sim.size} pbf-warp run --resume {out} --distributed" if every
                        else "")
                print(f"{signal.Signals(stop.signum).name}: stopped after frame {sim.frame}; every finished frame was "
                      f"kept in {out}{hint}", file=sys.stderr)
            return stop.exit_code
        if root:
            if not args.quiet:
                print(f"wrote {out} (frames in {frames_dir(out)})", file=sys.stderr)
            if args.flatten:
                from .usd_export import flatten

                flat = flatten(out, flattened_path(out))
                if not args.quiet:
                    print(f"wrote {flat}", file=sys.stderr)
    sim.close()
    return EXIT_OK
