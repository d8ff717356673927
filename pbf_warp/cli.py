"""The ``pbf-warp`` command line: ``scenes``, ``run``, ``render``, ``flatten``, ``info``, ``bench`` and ``validate``.

Exit codes: 0 success; 1 a run that failed (diverged, or the output could not be written), or a validation case
outside its tolerance; 2 bad input (one line on stderr naming the file and the key, no traceback); 130 / 143
stopped by SIGINT (Ctrl-C) / SIGTERM after finishing the current frame (every finished frame is kept).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143


class BadInput(Exception):
    """Raised for anything the user can fix; printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        raise BadInput(f"{self.prog}: {message} (see '{self.prog} --help')")


def substep_summary(sim) -> str:
    """The closing line of a run about the substeps its frames took (the CFL and depth rules, max_substeps)."""
    h, p = sim.substep_history, sim.params
    note = f"substeps per frame {min(h)}-{max(h)} (mean {sum(h) / len(h):.2f}, CFL {p.cfl})"
    if sim.depth_substeps > p.substeps:
        note += (f"; at least {sim.depth_substeps} for the water's depth "
                 f"(simulation.max_depth_number {p.depth_number_limit:.2f})")
    if sim.substeps_capped:
        note += f"; {sim.substeps_capped} frame(s) wanted more than max_substeps"
    return note


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pbf-warp", description="Position Based Fluids in NVIDIA Warp, exported to USD.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser,
                           metavar="{scenes,run,render,flatten,info,bench,validate}")
    sub.required = True
    sub.add_parser("scenes", help="list the bundled scenes")
    sub.add_parser("info", help="versions of warp, usd and numpy, and the devices")
    b = sub.add_parser("bench", help="time the standard workload (ms per substep), or the USD export (--export)")
    b.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    b.add_argument("--sizes", default=None, help="particle counts, e.g. 16k,64k,1M (default depends on the device)")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.add_argument("--export", action="store_true",
                   help="time the USD export per frame with synthetic frames instead (default sizes 100k,1M)")
    b.add_argument("--overhead", action="store_true",
                   help="what materials and USD export add per frame over the bare solver (default sizes: 64k on the "
                        "CPU, 1M on CUDA)")
    b.add_argument("--frames", type=int, default=None,
                   help="frames written per size with --export (default: 10), or per timed block of each configuration "
                        "with --overhead (default: 60 on CUDA, one second of animation and more frames than the "
                        "exporter's slots, so a writer slower than the solver shows in every block; 10 on the CPU)")
    b.add_argument("--writers", default=None, metavar="N[,M...]",
                   help="with --export: time only the writer processes, for these counts (frames/s sustained, and "
                        "what a device stand-in solver pays per frame); with --overhead: the export "
                        "configuration's writer processes (one count; default: the exporter's)")
    b.add_argument("--rounds", type=int, default=None, metavar="N",
                   help="with --overhead: timed rounds, each a block of --frames frames of every configuration in turn "
                        "(default: 3); more rounds of fewer frames steady the medians on a shared machine")
    b.add_argument("--solver-ms", type=float, default=None, metavar="MS",
                   help="with --export --writers: the device stand-in solver's frame [ms] (default: half of one "
                        "writer's time for a layer)")
    f = sub.add_parser("flatten", help="compose a stage written by 'run' into one self-contained .usdc")
    f.add_argument("stage", help="the root layer written by 'run', e.g. out/dam_break.usd")
    f.add_argument("--out", default=None, help="output .usdc (default: <stage>.flat.usdc beside it)")
    f.add_argument("--force", action="store_true", help="overwrite an existing output")
    r = sub.add_parser("run", help="simulate a scene and write a USD stage")
    r.add_argument("scene", nargs="?", default=None,
                   help="a bundled scene name (see 'pbf-warp scenes') or a path to a .toml file")
    r.add_argument("--frames", type=int, default=None,
                   help="number of frames (default: the scene's); with --resume, the frame to run to")
    r.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    r.add_argument("--out", default=None, help="output stage (default: out/<scene>.usd)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set simulation.iterations=6 (repeatable)")
    r.add_argument("--force", action="store_true", help="overwrite an existing output")
    r.add_argument("--flatten", action="store_true",
                   help="also write the whole run as one self-contained .usdc (<out>.flat.usdc) at the end")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--writers", type=int, default=None, metavar="N",
                   help="USD writer processes (default: min(8, cores - 1)); frames are written in parallel, the "
                        "stage names them in order")
    r.add_argument("--distributed", action="store_true",
                   help="split the scene over the MPI ranks (start with mpirun / mpiexec / srun); "
                        "rank 0 writes the stage (pbf_warp.distributed)")
    r.add_argument("--mpi-cuda", choices=("auto", "staged", "direct"), default=None,
                   help="with --distributed: exchanges through host buffers (staged), or device arrays straight to a "
                        "CUDA-aware MPI (direct); auto: direct where the MPI says it supports CUDA (default: "
                        "$PBF_WARP_MPI_CUDA, else auto)")
    r.add_argument("--preview", nargs="?", const="", default=None, metavar="DIR",
                   help="also render every frame as it is simulated, into DIR (default: next to --out, <stem>_preview)")
    _add_look_arguments(r)
    v = sub.add_parser("render", help="render an exported stage to PNG frames (and a video)")
    v.add_argument("stage", help="a USD stage written by 'pbf-warp run' (.usd, .usda, .usdc)")
    v.add_argument("--out", default=None, help="folder for frame_NNNN.png (default: out/<stage stem>_frames)")
    v.add_argument("--frames", default=None, metavar="START:STOP[:STEP]",
                   help="which of the stage's frames, as a Python slice over them (default: all)")
    v.add_argument("--camera", default=None, metavar="PRIM", help="a UsdGeom.Camera prim path (default: the stage's "
                   "first camera, else one framing the container)")
    v.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    v.add_argument("--force", action="store_true", help="overwrite frames already in --out")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_look_arguments(v)
    r.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="save the whole state every N frames, and when the run ends or is stopped "
                        "(<out>.frames/checkpoint.npz), so that --resume can continue it")
    r.add_argument("--resume", default=None, metavar="STAGE",
                   help="continue the run that wrote STAGE from its checkpoint (instead of a SCENE)")
    v = sub.add_parser("validate", help="compare with experiments and analytical results; plots and a report")
    v.add_argument("cases", nargs="*", metavar="CASE",
                   help="hydrostatic, dam_break, resolution, energy (default: all)")
    v.add_argument("--out", default="out/validate",
                   help="folder for report.md and one <case>.png per case, replaced if there (default: out/validate)")
    v.add_argument("--quick", action="store_true",
                   help="coarser runs (a few seconds a case; the dam break and resolution at twice the radius)")
    v.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    return p


def _add_look_arguments(p):
    g = p.add_argument_group("look (render and --preview)")
    g.add_argument("--video", default=None, metavar="FILE", help="also write the frames as one video (.mp4 or .gif)")
    g.add_argument("--resolution", default="1280x720", metavar="WxH", help="image size in pixels (default: 1280x720)")
    g.add_argument("--fov", type=float, default=None, help="vertical field of view in degrees (default: the camera's, "
                   "else 40)")
    g.add_argument("--shading", choices=("flat", "diffuse", "phong"), default="phong",
                   help="flat colour, diffuse (Lambert), or phong (Blinn-Phong diffuse + specular; default)")
    g.add_argument("--color", action="append", default=None, metavar="SCHEME|MATERIAL=SCHEME",
                   help="material (default: each material's own colour, colour scheme and opacity) or velocity (all "
                        "by speed, faster particles lighter and more transparent); MATERIAL=material|velocity sets "
                        "one material's scheme (repeatable)")
    g.add_argument("--opacity", action="append", default=None, metavar="MATERIAL=A",
                   help="draw MATERIAL's particles with opacity A in [0, 1], e.g. milk_tea=0.06 (repeatable)")
    g.add_argument("--speed-max", type=float, default=None, metavar="M/S",
                   help="speed at the fast end of --color velocity (default: sqrt(2 g H) of the container height H)")
    g.add_argument("--no-shadow", action="store_true", help="no soft shadow on the floor")
    g.add_argument("--no-floor", action="store_true", help="no floor (and so no shadow)")
    g.add_argument("--no-container", action="store_true", help="do not draw the container's edges")


def _cmd_scenes(args) -> int:
    from .scene import bundled_scenes, load_scene

    for name in bundled_scenes():
        scene = load_scene(name)
        print(f"{name:20s} {scene.description}")
    return EXIT_OK


def _cmd_info(args) -> int:
    import numpy
    import warp as wp

    from ._warp import init_warp

    notes = init_warp().strip()
    try:
        from pxr import Usd

        usd = ".".join(str(v) for v in Usd.GetVersion())
    except ImportError:
        usd = "not installed"
    from . import __version__

    print(f"pbf-warp {__version__}")
    print(f"warp     {wp.__version__}")
    print(f"usd      {usd}")
    print(f"numpy    {numpy.__version__}")
    print(f"python   {sys.version.split()[0]}")
    for d in wp.get_devices():
        print(f"device   {d.alias:8s} {d.name}")
    for line in notes.splitlines():
        print(f"note     {line.strip()}")
    return EXIT_OK


def _cmd_bench(args) -> int:
    from . import bench
    from .simulator import resolve_device

    writers = _parse_writer_counts(args.writers) if args.writers is not None else None
    if args.solver_ms is not None and not (args.export and writers):
        raise BadInput("--solver-ms: only with --export --writers N")
    if args.solver_ms is not None and not (args.solver_ms > 0 and math.isfinite(args.solver_ms)):
        raise BadInput(f"--solver-ms {args.solver_ms}: must be a positive number of milliseconds")
    if writers and not (args.export or args.overhead):
        raise BadInput("--writers: only with --export or --overhead")
    if args.export:
        from . import export_bench

        args.frames = 10 if args.frames is None else args.frames
        if args.frames < 1:
            raise BadInput(f"--frames {args.frames}: must be at least 1")
        try:
            sizes = bench.parse_sizes(args.sizes) if args.sizes else [100_000, 1_000_000]
        except ValueError as e:
            raise BadInput(str(e)) from None
        if writers:
            export_bench.run_writers(sizes, writers, frames=args.frames, as_json=args.json, solver_ms=args.solver_ms)
        else:
            export_bench.run(sizes, frames=args.frames, as_json=args.json)
        return EXIT_OK
    if writers and len(writers) != 1:
        raise BadInput(f"--writers {args.writers}: --overhead takes one writer count")
    device = resolve_device(args.device)
    if args.overhead:
        from . import overhead_bench

        if args.frames is None:
            args.frames = 60 if device.is_cuda else 10
        if args.frames < 1:
            raise BadInput(f"--frames {args.frames}: must be at least 1")
        if args.rounds is not None and args.rounds < 1:
            raise BadInput(f"--rounds {args.rounds}: must be at least 1")
        default = [1_000_000] if device.is_cuda else [64_000]
    else:
        default = bench.DEFAULT_SIZES["cuda" if device.is_cuda else "cpu"]
    try:
        sizes = bench.parse_sizes(args.sizes) if args.sizes else default
    except ValueError as e:
        raise BadInput(str(e)) from None
    if args.overhead:
        overhead_bench.run(sizes, device, frames=args.frames, as_json=args.json,
                           writers=writers[0] if writers else None, rounds=args.rounds or overhead_bench.ROUNDS)
        return EXIT_OK
    bench.run(sizes, device, as_json=args.json)
    return EXIT_OK


def _parse_writer_counts(text: str) -> list[int]:
    """--writers N[,M...] of bench: writer counts, each at least 1."""
    out = []
    for part in text.split(","):
        try:
            n = int(part.strip())
        except ValueError:
            n = 0
        if n < 1:
            raise BadInput(f"--writers {text!r}: expected writer counts of at least 1, e.g. --writers 4,8")
        out.append(n)
    return out


def _parse_overrides(items: list[str]) -> dict:
    from .scene import parse_override_value

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise BadInput(f"--set {item!r}: expected KEY=VALUE, e.g. --set simulation.iterations=6")
        out[key.strip()] = parse_override_value(value.strip())
    return out


def check_output_path(path: Path, force: bool, *, flag: str = "--out", also: tuple[Path, ...] = ()):
    """Refuse an existing output (without force) or a place that cannot be written, before any simulation.

    ``also``: further paths that the output consists of (the stage's frames folder, a flattened copy); any of
    them existing counts as an existing output. Writability is tried, not guessed from permission bits (root
    passes those everywhere): the parent folder is created and a probe file written and removed in it.
    """
    import tempfile

    if path.is_dir():
        raise BadInput(f"{flag} {path}: is a directory")
    if not force:
        for p in (path, *also):
            if p.exists():
                what = "already exists" if p == path else f"{p} already exists"
                raise BadInput(f"{flag} {path}: {what} (use --force to overwrite)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".pbf-warp-probe-"):
            pass
    except OSError as e:
        raise BadInput(f"{flag} {path}: cannot write there ({e.strerror or e})") from None
    if path.exists() and not os.access(path, os.W_OK):
        raise BadInput(f"{flag} {path}: file is not writable")
    frames = [p for p in also if p.suffix == ".frames"]
    for p in frames:
        if p.exists() and not p.is_dir():
            raise BadInput(f"{flag} {path}: {p} is in the way (the stage's frames go in that folder)")
    for p in also:
        if p not in frames and p.is_dir():
            raise BadInput(f"{flag} {path}: {p} is a directory")


def _look(args):
    """RenderSettings from the look flags; BadInput for a bad value."""
    from .render import RenderSettings

    w, sep, h = args.resolution.lower().partition("x")
    try:
        width, height = int(w), int(h)
    except ValueError:
        raise BadInput(f"--resolution {args.resolution}: expected WIDTHxHEIGHT, e.g. 1280x720") from None
    if not sep or not (1 <= width <= 16384 and 1 <= height <= 16384):
        raise BadInput(f"--resolution {args.resolution}: expected WIDTHxHEIGHT with sides in [1, 16384]")
    if args.fov is not None and not 1.0 <= args.fov <= 170.0:
        raise BadInput(f"--fov {args.fov}: must be in [1, 170] degrees")
    if args.speed_max is not None and not args.speed_max > 0:
        raise BadInput(f"--speed-max {args.speed_max}: must be positive")
    if args.video is not None:
        from .render_io import VideoWriter

        why = VideoWriter.check(args.video, width, height)
        if why:
            raise BadInput(f"--video {args.video}: {why}")
    color, schemes, opacity = "material", {}, {}
    for value in args.color or ():
        name, sep, scheme = value.rpartition("=")
        if scheme not in ("material", "velocity") or (sep and not name):
            raise BadInput(f"--color {value}: expected material, velocity or MATERIAL=material|velocity")
        if sep:
            schemes[name] = scheme
        else:
            color = scheme
    for value in args.opacity or ():
        name, sep, a = value.partition("=")
        try:
            alpha = float(a)
        except ValueError:
            alpha = None
        if not (sep and name) or alpha is None or not 0.0 <= alpha <= 1.0:
            raise BadInput(f"--opacity {value}: expected MATERIAL=A with A in [0, 1], e.g. milk_tea=0.06")
        opacity[name] = alpha
    return RenderSettings(width=width, height=height, shading=args.shading, color=color, speed_max=args.speed_max,
                          shadow=not args.no_shadow, floor=not args.no_floor, container=not args.no_container,
                          material_schemes=tuple(schemes.items()), material_opacity=tuple(opacity.items()))


def check_frames_dir(path: Path, force: bool, flag: str = "--out", video: str | None = None):
    """Refuse a folder that already holds frames (without force) or cannot be written, and the same for the video
    file, before any work."""
    if path.exists() and not path.is_dir():
        raise BadInput(f"{flag} {path}: exists and is not a folder")
    if path.is_dir() and any(path.glob("frame_*.png")) and not force:
        raise BadInput(f"{flag} {path}: already holds frames (use --force to overwrite)")
    if video is not None:
        check_output_path(Path(video), force)
    check_output_path(path / "frame_0000.png", True)


def _with_fov(camera, fov):
    from dataclasses import replace

    return camera if camera is None or fov is None else replace(camera, fov=fov)


def _cmd_render(args) -> int:
    from .preview import render_stage, select_frames, unknown_materials
    from .render import Camera
    from .render_io import StageError, StageReader
    from .simulator import resolve_device

    settings = _look(args)
    device = resolve_device(args.device)
    stage = Path(args.stage)
    out = Path(args.out) if args.out else Path("out") / f"{stage.stem}_frames"
    try:
        reader = StageReader(stage)
        times = select_frames(reader.times(), args.frames)
        camera = _with_fov(reader.camera(args.camera), args.fov)
    except StageError as e:
        raise BadInput(str(e)) from None
    except ValueError as e:
        raise BadInput(f"--frames: {e}") from None
    if not times:
        raise BadInput(f"--frames {args.frames}: selects none of the stage's {len(reader.times())} frames")
    why = unknown_materials(settings, reader.material_names())
    if why:
        raise BadInput(f"{stage}: {why}")
    check_frames_dir(out, args.force, video=args.video)
    if camera is None:
        lower, upper = reader.box()
        camera = Camera.framing(lower, upper, aspect=settings.width / settings.height, fov=args.fov or 40.0)
    if not args.quiet:
        print(f"{stage}: {len(times)} frames at {settings.width}x{settings.height} on {device} -> {out}", file=sys.stderr)
    written = render_stage(reader, out, settings, camera=camera, times=times, video=args.video, device=device,
                           progress=not args.quiet)
    if not args.quiet:
        print(f"wrote {len(written)} frames to {out}" + (f" and {args.video}" if args.video else ""), file=sys.stderr)
    return EXIT_OK


class _StopOnSignals:
    """SIGINT and SIGTERM ask the run to stop after the frame it is on; a second SIGINT stops it at once
    (KeyboardInterrupt: the frames already handed to the writer are still written)."""

    def __init__(self):
        self.signum = None

    def __enter__(self):
        import signal

        self._saved = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        import signal

        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        return False

    def _handle(self, signum, frame):
        import signal

        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping after this frame (Ctrl-C again stops at once)",
              file=sys.stderr, flush=True)

    def __call__(self) -> bool:
        return self.signum is not None

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _check_preview_materials(settings, scene):
    """The per-material look flags of a preview name materials of the scene."""
    if settings is not None:
        from .preview import unknown_materials

        why = unknown_materials(settings, sorted({b.material for b in scene.fluids + scene.rigids}))
        if why:
            raise BadInput(f"{scene.source}: {why}")


def _resume_target(args):
    """``run --resume STAGE``: the stage, the checkpoint's scene and data, the frame to run to and the checkpoint
    interval; BadInput where they cannot be used."""
    from . import checkpoint

    for flag, given in (("SCENE", args.scene), ("--out", args.out), ("--set", args.overrides)):
        if given:
            raise BadInput(f"--resume {args.resume}: takes no {flag} (the checkpoint holds the scene and the output)")
    out = Path(args.resume)
    ckpt = checkpoint.checkpoint_path(out)
    if not out.is_file():
        raise BadInput(f"--resume {out}: no such stage")
    if not ckpt.is_file():
        raise BadInput(f"--resume {out}: no checkpoint at {ckpt} (run with --checkpoint-every N)")
    scene, data = checkpoint.load(ckpt)
    end = int(data["end_frame"]) if args.frames is None else args.frames
    if end < int(data["frame"]):
        raise BadInput(f"--frames {end}: the checkpoint is at frame {int(data['frame'])} already")
    every = args.checkpoint_every or int(data["every"])
    check_output_path(out, True)
    return out, scene, data, end, every


def _cmd_run(args) -> int:
    from . import checkpoint
    from .scene import load_scene
    from .simulator import DivergenceError, Simulator, resolve_device
    from .usd_export import ExportError, flattened_path, frames_dir

    if args.frames is not None and args.frames < 0:
        raise BadInput(f"--frames {args.frames}: must be non-negative")
    if args.video is not None and args.preview is None:
        raise BadInput("--video: needs --preview (to render a stage afterwards, use 'pbf-warp render')")
    settings = _look(args) if args.preview is not None else None  # the look flags, checked before any output
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise BadInput(f"--checkpoint-every {args.checkpoint_every}: must be at least 1")
    if args.writers is not None and args.writers < 1:
        raise BadInput(f"--writers {args.writers}: must be at least 1")
    if args.distributed:
        from .cli_distributed import run_distributed

        return run_distributed(args)
    if args.mpi_cuda is not None:
        raise BadInput("--mpi-cuda: only with --distributed")
    with _StopOnSignals() as stop:
        device = resolve_device(args.device)
        data = None
        if args.resume is not None:
            out, scene, data, end, every = _resume_target(args)
            _check_preview_materials(settings, scene)
        else:
            if args.scene is None:
                raise BadInput("run: give a SCENE, or --resume STAGE (see 'pbf-warp run --help')")
            scene = load_scene(args.scene, overrides=_parse_overrides(args.overrides))
            _check_preview_materials(settings, scene)
            out = Path(args.out) if args.out else Path("out") / f"{scene.name}.usd"
            if out.suffix not in (".usd", ".usda", ".usdc"):
                raise BadInput(f"--out {out}: expected a .usd, .usda or .usdc file")
            also = (frames_dir(out),) + ((flattened_path(out),) if args.flatten else ())
            check_output_path(out, args.force, also=also)
            end = scene.simulation.frames if args.frames is None else args.frames
            every = args.checkpoint_every
        preview_dir = None
        if args.preview is not None:
            preview_dir = Path(args.preview) if args.preview else out.with_name(f"{out.stem}_preview")
            check_frames_dir(preview_dir, args.force, "--preview", video=args.video)
        sim = Simulator(scene, device=device)
        if data is not None:
            checkpoint.restore(sim, data)
        else:
            checkpoint.checkpoint_path(out).unlink(missing_ok=True)  # a stale one of an earlier run (--force)
        frames = end - sim.frame
        if not args.quiet:
            what = f"from frame {sim.frame} to {end}" if data is not None else f"{frames} frames"
            print(f"{scene.name}: {sim.particle_count} particles on {sim.device}, {what} -> {out}", file=sys.stderr)

        def save(s):
            checkpoint.save(s, checkpoint.checkpoint_path(out), end_frame=end, every=every)

        preview = None
        if preview_dir is not None:
            from .preview import SimulationPreview
            from .render import Camera

            camera = None
            if scene.camera is not None:
                c = scene.camera
                camera = Camera(c.position, c.target, c.up, args.fov or c.fov)
            elif args.fov is not None:
                camera = Camera.framing(scene.domain.lower, scene.domain.upper,
                                        aspect=settings.width / settings.height, fov=args.fov)
            preview = SimulationPreview(sim, settings, preview_dir, camera=camera, video=args.video)
        start = sim.frame

        def on_frame(s):
            if preview is not None:
                preview(s)
            if every and s.frame > start and s.frame % every == 0:
                save(s)

        try:
            sim.run(frames=frames, output=out, progress=not args.quiet, resume=data is not None, stop=stop,
                    writers=args.writers,
                    on_frame=on_frame)
        except DivergenceError as e:
            print(f"error: {e}", file=sys.stderr)
            return EXIT_FAILED
        except ExportError as e:
            cause = e.__cause__
            why = f"{cause.strerror}: {cause.filename}" if isinstance(cause, OSError) and cause.strerror else str(e)
            print(f"error: {out}: writing the stage failed after frame {sim.frame}: {why}", file=sys.stderr)
            return EXIT_FAILED
        finally:
            if preview is not None:
                preview.close()
        if every and (sim.frame % every != 0 or sim.frame == 0):
            save(sim)  # where the run ended or was stopped
        if not args.quiet:
            if sim.substep_history:
                print(substep_summary(sim), file=sys.stderr)
        if stop():
            import signal

            hint = f"; continue with: pbf-warp run --resume {out}" if every else ""
            print(f"{signal.Signals(stop.signum).name}: stopped after frame {sim.frame}; every finished frame was "
                  f"kept in {out}{hint}", file=sys.stderr)
            return stop.exit_code
        if not args.quiet:
            print(f"wrote {out} (frames in {frames_dir(out)})"
                  + (f" and preview frames to {preview_dir}" if preview is not None else ""), file=sys.stderr)
        if args.flatten:
            from .usd_export import flatten

            flat = flatten(out, flattened_path(out))
            if not args.quiet:
                print(f"wrote {flat}", file=sys.stderr)
    return EXIT_OK


def _cmd_flatten(args) -> int:
    from .usd_export import flatten, flattened_path

    src = Path(args.stage)
    if not src.is_file():
        raise BadInput(f"{src}: no such stage")
    dst = Path(args.out) if args.out else flattened_path(src)
    if dst.suffix != ".usdc":
        raise BadInput(f"--out {dst}: expected a .usdc file")
    if dst.resolve() == src.resolve():
        raise BadInput(f"--out {dst}: is the stage itself")
    check_output_path(dst, args.force)
    from pxr import Tf

    try:
        flatten(src, dst)
    except Tf.ErrorException as e:
        raise BadInput(f"{src}: cannot be opened as a USD stage ({str(e).strip().splitlines()[-1]})") from None
    print(f"wrote {dst}", file=sys.stderr)
    return EXIT_OK


def _cmd_validate(args) -> int:
    from . import validate
    from .simulator import resolve_device

    names = list(dict.fromkeys(args.cases)) or list(validate.CASE_NAMES)
    for name in names:
        if name not in validate.CASE_NAMES:
            raise BadInput(f"validate: unknown case {name!r} (cases: {', '.join(validate.CASE_NAMES)})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: is not a directory")
    check_output_path(out / "report.md", True)
    device = resolve_device(args.device)
    command = " ".join(["pbf-warp validate", *names, *(["--quick"] if args.quick else [])])
    log = lambda line: print(line, file=sys.stderr)  # noqa: E731
    return validate.run(names, out, size="quick" if args.quick else "full", device=device, command=command, log=log)


def main(argv: list[str] | None = None) -> int:
    from .scene import SceneError
    from .simulator import DeviceError

    try:
        args = _build_parser().parse_args(argv)
        return {"scenes": _cmd_scenes, "info": _cmd_info, "run": _cmd_run, "render": _cmd_render, "flatten": _cmd_flatten,
                "bench": _cmd_bench, "validate": _cmd_validate}[args.command](args)
    except (BadInput, SceneError, DeviceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted: every finished frame was kept", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    # `python -m pbf_warp.cli`: run the imported module's main, not this __main__ copy's, so that the commands in
    # other modules (pbf_warp.cli_distributed) raise and catch the same BadInput
    from pbf_warp.cli import main as _main

    sys.exit(_main())
