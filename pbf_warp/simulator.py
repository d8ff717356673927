"""The user-facing Simulator: a scene on a device, advanced frame by frame."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import warp as wp

from ._warp import init_warp
from .kernels import guards
from .model import Model
from .scene import Scene, load_scene
from .solver import SolverPBF


class DeviceError(ValueError):
    """The requested device does not exist on this machine."""


def resolve_device(device):
    """A Warp device from "cpu", "cuda", "cuda:N" or None (Warp's default); DeviceError if it is not here."""
    init_warp()
    if device is None:
        return wp.get_device()
    name = str(device)
    if name.startswith("cuda"):
        if wp.get_cuda_device_count() == 0:
            raise DeviceError(f"device {name!r}: no CUDA device is available on this machine (use --device cpu)")
        if name != "cuda":
            try:
                index = int(name.split(":", 1)[1])
            except (IndexError, ValueError):
                raise DeviceError(f"device {name!r}: expected 'cpu', 'cuda' or 'cuda:N'") from None
            if not 0 <= index < wp.get_cuda_device_count():
                raise DeviceError(f"device {name!r}: only {wp.get_cuda_device_count()} CUDA device(s) here")
    elif name != "cpu":
        raise DeviceError(f"device {name!r}: expected 'cpu', 'cuda' or 'cuda:N'")
    return wp.get_device(name)


class DivergenceError(RuntimeError):
    """The state of a frame held NaN or inf; ``frame`` is that frame, the last good one is ``frame - 1``."""

    def __init__(self, frame: int, message: str):
        super().__init__(message)
        self.frame = frame


def column_depth(positions: np.ndarray, gravity, radius: float) -> float:
    """The depth [m] of the deepest column of particles along gravity [m/s^2]: with gravity along an axis, the
    layers of particles (positions [m], shape [N, 3]; layers 2r apart, r [m]) stacked in each column one lattice
    spacing 2r wide, times 2r, so that air between a falling drop and a pool does not count (and two blocks whose
    lattices are offset sideways, which may share a column, count each layer once); otherwise their extent along
    gravity plus r at either end. 0 without gravity or particles."""
    g = np.asarray(gravity, np.float64)
    x = np.asarray(positions, np.float64)
    if not np.any(g) or len(x) == 0:
        return 0.0
    axes = np.flatnonzero(g)
    if len(axes) == 1:
        a, b = [k for k in range(3) if k != axes[0]]
        cells = np.floor((x - x.min(0)) / (2.0 * radius) + 0.5).astype(np.int64)  # lattice site indices
        dims = cells.max(0) + 1
        column = cells[:, a] * dims[b] + cells[:, b]
        site = np.unique(column * dims[axes[0]] + cells[:, axes[0]])  # one entry per occupied (column, layer)
        _, count = np.unique(site // dims[axes[0]], return_counts=True)
        return float(count.max()) * 2.0 * radius
    along = x @ (g / np.linalg.norm(g))
    return float(along.max() - along.min()) + 2.0 * radius


def depth_substeps(positions: np.ndarray, gravity, radius: float, fps: float, limit: float) -> int:
    """The fewest substeps a frame needs so that the depth number g D dt^2 / r^2 stays at most `limit` [-]
    (SimulationParams.max_depth_number): D [m] the deepest column of `positions` [m] (column_depth), gravity g
    [m/s^2], r [m], dt = 1 / (fps n). 1 without a limit (0), gravity or particles. Pressure in PBF builds through
    each substep's corrections, so the depth that a fixed number of iterations holds up grows with 1 / dt^2: a
    60-layer column at r = 4 mm (depth number 4.1 at 4 substeps of a 60 fps frame) blew apart at 4 substeps and
    held at 6 (benchmarks/deep_column.py)."""
    g = float(np.linalg.norm(gravity))
    depth = column_depth(positions, gravity, radius)
    if limit <= 0.0 or depth == 0.0:
        return 1
    n = math.sqrt(g * depth / limit) / (radius * fps)
    if not n < 1e9:  # a limit of next to nothing: more than any max_substeps, which caps it
        return 10**9
    return max(1, math.ceil(n * (1.0 - 1e-9)))


class Simulator:
    """A scene simulated with PBF on one device.

    scene: a Scene, or a bundled scene name / path to a .toml file. device: "cpu", "cuda", "cuda:0" or None for
    Warp's default. use_graph: capture each frame as a CUDA graph and replay it (CUDA only; default on).

    **Substeps (CFL).** A frame takes ``substeps`` substeps, chosen before it starts from the largest speed
    v_max of the frame before (measured on the device after every substep, read back once per frame): the
    fewest n >= ``simulation.substeps`` with (v_max + |g| / fps) / (fps n) <= cfl h, that is, a particle at the
    speed it may reach by the end of the frame moves at most cfl h per substep; at most
    ``simulation.max_substeps``. The choice lags one frame behind the speeds, so that no substep waits for a
    read-back; a frame in which the speed grows much faster than gravity can make it (an impact) runs with the
    count chosen before. ``substep_history`` holds the count of every frame run; ``substeps_capped`` counts the
    frames that needed more than ``max_substeps``.

    **Substeps (depth).** Deep water needs short substeps too: a frame takes at least ``depth_substeps``, the
    fewest that keep the depth number g D dt^2 / r^2 of the scene's particles (their depth D along gravity at the
    start) at most ``simulation.max_depth_number`` (:func:`depth_substeps`); with the defaults the bundled scenes
    keep their 4, and the dam break at r = 2 mm takes 8.

    **Guards.** After every substep the speed is clamped to ``simulation.max_speed`` (if set), and a
    device-side flag records any NaN or inf in positions, velocities or the solver's warm-start lambda (also in
    the state a frame starts from, since a NaN entering a substep can leave it looking finite); it is
    read once per frame, and a frame that raised it raises :class:`DivergenceError` (``frame`` is not
    advanced, so ``sim.frame`` is the last good frame; the state itself is the diverged one).
    """

    def __init__(self, scene: Scene | str | Path, device=None, *, use_graph: bool = True):
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        self.scene = scene
        self.device = resolve_device(device)
        self.params = scene.simulation
        with wp.ScopedDevice(self.device):
            self.model = Model(scene, self.device)
            self.state = self.model.state()
            self.solver = SolverPBF(self.model, self.params)
            wp.load_module(guards, device=self.device)  # before any capture
            self._nonfinite = wp.zeros(1, dtype=int, device=self.device)  # sticky over a frame
            self._speed_max = wp.zeros(1, dtype=float, device=self.device)  # max |v| over a frame's substeps [m/s]
        self._set_depth_floor(self.model.initial_positions)  # sets depth_substeps and the first frame's substeps
        self.substep_history: list[int] = []  # substeps each frame took
        self.substeps_capped = 0  # frames that wanted more than max_substeps
        self.max_speed = 0.0  # the largest speed of the last frame [m/s]
        self.frame_dt = 1.0 / self.params.fps
        self.frame = 0
        self.use_graph = use_graph and self.device.is_cuda
        self._graphs: dict[int, object] = {}  # one captured frame per substep count
        self._frames_stepped = 0  # by this object: the first runs eagerly, loading everything

    # -- properties of the public contract
    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.frame * self.frame_dt

    @property
    def dt(self) -> float:
        """The substep [s] the next frame will take: frame_dt / substeps (substeps may change with the CFL rule)."""
        return self.frame_dt / self.substeps

    @property
    def particle_count(self) -> int:
        return self.model.particle_count

    @property
    def particle_radius(self) -> float:
        """r [m]."""
        return self.model.particle_radius

    @property
    def material_names(self) -> list[str]:
        return list(self.model.material_names)

    @property
    def body_count(self) -> int:
        """Rigid bodies in the scene."""
        return self.model.body_count

    @property
    def body_materials(self) -> list[str]:
        """The material of each rigid body."""
        return list(self.model.body_material)

    # -- stepping
    def _simulate_frame(self, substeps: int):
        dt = self.frame_dt / substeps
        self._nonfinite.zero_()
        self._speed_max.zero_()
        self._check()  # the state the frame starts from, which the caller may have set
        for _ in range(substeps):
            self.solver.step(self.state, self.state, dt)
            if self.params.max_speed is not None:
                self.solver.launch(guards.clamp_speed, self.particle_count, [self.params.max_speed],
                                   [self.state.particle_v])
            self._check()

    def _check(self):
        """The finite check and the speed maximum (see kernels/guards.py); NaN entering a substep can leave it
        looking finite (the collision clamps put a NaN position on a wall), so it is done before and after."""
        s, n = self.state, self.particle_count
        wp.launch(guards.check_state, n, [s.particle_x, s.particle_v, self.solver.lam_acc],
                  [self._nonfinite, self._speed_max], device=self.device)  # atomics: one plain launch

    def _set_depth_floor(self, positions: np.ndarray):
        """depth_substeps, the fewest substeps a frame may take for the depth of the scene's particles at
        `positions` [m] (the whole scene's), and the first frame's count: the scene's, or more for deep water, under
        max_substeps."""
        p = self.params
        self.depth_substeps = depth_substeps(positions, p.gravity, self.model.particle_radius, p.fps,
                                             p.depth_number_limit)
        self.substeps = min(max(p.substeps, self.depth_substeps), p.substep_limit)  # substeps the next frame takes

    def _next_substeps(self, speed: float) -> int:
        """The CFL substep count for a frame that starts with the largest speed `speed` [m/s]."""
        p = self.params
        reach = p.cfl * self.model.smoothing_radius  # the most a particle may move in one substep [m]
        v = speed + float(np.linalg.norm(p.gravity)) * self.frame_dt
        wanted = max(p.substeps, self.depth_substeps, int(math.ceil(v * self.frame_dt / reach)))
        if wanted > p.substep_limit:
            self.substeps_capped += 1
        return min(wanted, p.substep_limit)

    def step(self):
        """Advance one frame (all of its substeps).

        On CUDA the first frame runs eagerly (compiling and loading every kernel); a later frame is captured as
        a graph the first time its substep count comes up (``wp.ScopedCapture`` records without running), and
        every later frame with that count replays it. Reads back two numbers, once per frame.
        """
        substeps = self.substeps
        with wp.ScopedDevice(self.device):
            if self.use_graph and self._frames_stepped > 0:
                if substeps not in self._graphs:
                    with wp.ScopedCapture(device=self.device) as capture:
                        self._simulate_frame(substeps)
                    self._graphs[substeps] = capture.graph
                wp.capture_launch(self._graphs[substeps])
            else:
                self._simulate_frame(substeps)
        self._frames_stepped += 1
        nonfinite = int(self._nonfinite.numpy()[0])  # the one synchronisation of a frame
        if nonfinite:
            raise self._divergence(self.frame + 1, substeps)
        self.frame += 1
        self.substep_history.append(substeps)
        self.max_speed = float(self._speed_max.numpy()[0])
        self.substeps = self._next_substeps(self.max_speed)

    def _divergence(self, frame: int, substeps: int) -> DivergenceError:
        p = self.params
        hints = [f"more substeps (simulation.substeps = {p.substeps})", f"a smaller simulation.cfl ({p.cfl})"]
        if p.max_speed is None:
            hints.append("a speed limit (simulation.max_speed, m/s)")
        hints.append(f"a larger simulation.relaxation ({p.relaxation})")
        if p.over_relaxation > 0.7 or p.chebyshev_rho > 0.9:
            hints.append(f"simulation.over_relaxation <= 0.7 ({p.over_relaxation}) and chebyshev_rho <= 0.9 "
                         f"({p.chebyshev_rho})")
        return DivergenceError(
            frame,
            f"{self.scene.source}: frame {frame}: the simulation diverged (NaN or inf in the particle state after "
            f"{substeps} substeps); frames up to {frame - 1} are kept. Try " + ", ".join(hints[:-1]) + " or "
            + hints[-1],
        )

    def run(self, frames: int | None = None, output: str | Path | None = None, *, progress: bool = True,
            resume: bool = False, stop=None, on_frame=None, writers: int | None = None):
        """Run `frames` frames (default: the scene's), writing every frame to a USD stage if `output` is given.

        The stage (see ``UsdExporter``) holds the state the run starts from at time code ``sim.frame`` and every
        later frame at its own frame number. Its layers are written by a writer process while the next frames
        are simulated; if the run is interrupted or fails, every frame finished before that is kept.

        resume: continue the stage already at `output` (its frames up to ``sim.frame`` are kept, later ones
        replaced) instead of starting a new one. stop: a callable checked after every frame; when it returns
        true the run ends there. on_frame: called with the simulator after every frame has been handed to the
        writer (checkpoints). The preview renderer uses it too:
        it is also called once with the starting state, before the first frame. writers: how many writer
        processes write the stage (default: UsdExporter's, min(8, cores - 1)).
        """
        import contextlib

        from .progress import progress_bar

        frames = self.params.frames if frames is None else frames
        exporter = contextlib.nullcontext()
        if output is not None and self._writes_output:
            from . import memory
            from .usd_export import UsdExporter

            memory.check_export(self.scene, self.particle_count, self.device)  # before a frame is written
            exporter = UsdExporter(output, fps=self.params.fps, writers=writers)
            if resume:
                exporter.resume(self)
        self.export_timings = getattr(exporter, "timings", None)  # the writer's, for a run's summary
        with exporter as usd:
            self._frame_done()
            if usd is not None and not resume:
                usd.write_frame(self)
            if on_frame is not None:
                on_frame(self)
            target = self.frame + frames
            with progress_bar(frames, enabled=progress and self._writes_output, desc=self.scene.name) as bar:
                while self.frame < target and not self._stop_requested(stop):
                    self.step()
                    self._frame_done()
                    if usd is not None:
                        usd.write_frame(self)
                    if on_frame is not None:
                        on_frame(self)
                    bar.set_postfix_str(f"{self.substep_history[-1]} substeps", refresh=False)
                    bar.update(1)
        return self

    # what a run loop does besides stepping; DistributedSimulator runs the same loop on every rank
    _writes_output = True  # this process writes the stage and shows the progress bar

    def _frame_done(self):
        """After a frame (and before the first): make the frame's particles readable here."""

    def _stop_requested(self, stop) -> bool:
        return stop is not None and bool(stop())

    # -- numpy copies
    def positions(self) -> np.ndarray:
        """Particle positions [m], shape (N, 3)."""
        return self.state.particle_x.numpy().copy()

    def velocities(self) -> np.ndarray:
        """Particle velocities [m/s], shape (N, 3)."""
        return self.state.particle_v.numpy().copy()

    def densities(self) -> np.ndarray:
        """Density [kg/m^3] from the last constraint evaluation (walls included), shape (N,)."""
        return self.solver.density.numpy().copy()

    def lambda_sums(self) -> np.ndarray:
        """The solver's lambda summed over the last substep [m^2], shape (N,): the next substep's warm start, the
        one solver buffer a checkpoint must carry (pbf_warp.checkpoint)."""
        return self.solver.lam_acc.numpy().copy()

    def _restore(self, x: np.ndarray, v: np.ndarray, lam_acc: np.ndarray, density: np.ndarray):
        """Positions [m], velocities [m/s], lambda sums [m^2] and densities [kg/m^3] in particle order (a
        checkpoint's)."""
        self.state.particle_x.assign(x)
        self.state.particle_v.assign(v)
        self.solver.lam_acc.assign(lam_acc)
        self.solver.density.assign(density)

    def export_arrays(self) -> dict | None:
        """The Warp arrays that UsdExporter copies once a frame, straight into its shared memory (not copies: read
        them between steps, never write them): ``x`` positions [m] and ``v`` velocities [m/s] (N, vec3), ``rho``
        densities [kg/m^3] (N,), the arrays positions() / velocities() / densities() copy. None where a subclass
        gives those from elsewhere (DistributedSimulator: gathered from every rank): the exporter then reads them."""
        cls = type(self)
        if (cls.positions, cls.velocities, cls.densities) != (Simulator.positions, Simulator.velocities,
                                                               Simulator.densities):
            return None
        return {"x": self.state.particle_x, "v": self.state.particle_v, "rho": self.solver.density}

    def material_ids(self) -> np.ndarray:
        """Material index of each particle into material_names, shape (N,)."""
        return self.model.particle_material.numpy().copy()

    def body_ids(self) -> np.ndarray:
        """Rigid body of each particle, -1 for fluid, shape (N,). A body's particles are contiguous."""
        return self.model.particle_body.numpy().copy()

    def body_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Each body's centre of mass [m], shape (B, 3), and rotation from its rest shape as a unit quaternion
        (x, y, z, w), shape (B, 4): particle i of body b is at centre + rotate(quat, rest offset)."""
        return self.solver.body_transforms()

    def body_rest_centers(self) -> np.ndarray:
        """Each body's centre of mass in the scene's initial placement [m], shape (B, 3)."""
        return self.model.body_rest_centers()
