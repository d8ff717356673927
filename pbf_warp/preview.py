"""Rendering whole sequences: an exported stage (``pbf-warp render``) or a simulation as it runs (``run --preview``).

Frames are written as ``DIR/frame_NNNN.png`` (NNNN: the USD time code, or the simulated frame), optionally also as
one video, with a progress bar. Both draw the colliders as opaque solids (the stage's Cube and Sphere prims, the
scene's [[colliders]]) and take the per-material look of RenderSettings (material_schemes, material_opacity).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import warp as wp

from .render import Camera, Particles, Renderer, RenderSettings, Solid, default_speed_max
from .render_io import StageReader, VideoWriter, write_png


def frame_name(index: float) -> str:
    return f"frame_{int(round(index)):04d}.png"


class FrameSink:
    """Writes each rendered image as a PNG into out_dir and, if video is given, into that video too."""

    def __init__(self, out_dir: str | Path, *, video: str | Path | None = None, fps: float = 24.0,
                 size: tuple[int, int] = (1280, 720)):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.video = VideoWriter(video, fps, size) if video is not None else None
        self.written: list[Path] = []

    def write(self, index: float, image: np.ndarray):
        path = self.out_dir / frame_name(index)
        write_png(path, image)
        self.written.append(path)
        if self.video is not None:
            self.video.write(image)

    def close(self):
        if self.video is not None:
            self.video.close()


def select_frames(times: list[float], spec: str | None) -> list[float]:
    """times picked by a Python slice spec over their list, "START:STOP[:STEP]" (e.g. "0:60:2"), or one index."""
    if not spec:
        return times
    parts = spec.split(":")
    try:
        if len(parts) == 1:
            i = int(parts[0])
            return [times[i]] if -len(times) <= i < len(times) else []
        if len(parts) > 3:
            raise ValueError
        start, stop, step = (int(p) if p.strip() else None for p in parts + [""] * (3 - len(parts)))
    except ValueError:
        raise ValueError(f"expected START:STOP[:STEP] or one frame index, got {spec!r}") from None
    if step == 0:
        raise ValueError(f"step must not be 0, got {spec!r}")
    return times[slice(start, stop, step)]


def video_fps(reader: StageReader, times: list[float]) -> float:
    """Frames per second that play the selected time codes in real time (every 3rd frame of 60 fps: 20 fps)."""
    steps = np.diff([t for t in times if not math.isnan(t)])
    step = float(np.median(steps)) if len(steps) else 1.0
    return reader.stage.GetTimeCodesPerSecond() / step if step > 0 else reader.fps


def unknown_materials(settings: RenderSettings, names) -> str | None:
    """Why the per-material look flags of settings do not fit materials `names`, or None."""
    for flag, pairs in (("--color", settings.material_schemes), ("--opacity", settings.material_opacity)):
        for name, value in pairs:
            if name not in names:
                known = ", ".join(names) if names else "none named"
                return f"{flag} {name}={value}: no material {name!r} here (materials: {known})"
    return None


def material_look(settings: RenderSettings, materials, fallback_speed: float) -> tuple:
    """Per material (a list of Materials): colour (M, 3), opacity (M,) and the velocity scheme's speed [m/s] (M,),
    0 for one drawn in its colour; each material's own colour, opacity and colour scheme unless a per-material
    flag of settings names it. A velocity scheme runs up to settings.speed_max if given, else the material's
    speed_max, else fallback_speed."""
    over_scheme, over_alpha = dict(settings.material_schemes), dict(settings.material_opacity)
    colors = np.array([m.color for m in materials], np.float32).reshape(-1, 3)
    alpha = np.array([over_alpha.get(m.name, m.opacity) for m in materials], np.float32)
    smax = np.array([(settings.speed_max or m.speed_max or fallback_speed)
                     if over_scheme.get(m.name, m.color_scheme) == "velocity" else 0.0 for m in materials], np.float32)
    return colors, alpha, smax


def stage_look(particles: Particles, settings: RenderSettings, speed: float) -> Particles:
    """A stage's particles with the per-material flags applied. The stage's displayColor / displayOpacity already
    hold each material's colour, scheme and opacity, and a material keeps them unless a flag names it: opacity
    NAME=A replaces its opacity by A; color NAME=velocity colours it by the velocity scheme at `speed` [m/s] from
    its velocities, over the opacity A if given, else 1 (not the stage's, which may be a scheme's already)."""
    names = list(particles.material_names)
    if not names or (not settings.material_schemes and not settings.material_opacity):
        return particles
    over_scheme, over_alpha = dict(settings.material_schemes), dict(settings.material_opacity)
    ids = np.asarray(particles.material_ids)
    opacities = np.array(particles.opacities, np.float32)
    speed_max = np.zeros(len(ids), np.float32)
    for k, name in enumerate(names):
        mask = ids == k
        velocity = over_scheme.get(name) == "velocity"
        if name in over_alpha or velocity:
            opacities[mask] = over_alpha.get(name, 1.0)
        if velocity:
            speed_max[mask] = speed
    return replace(particles, opacities=opacities, speed_max=speed_max)


def render_stage(reader: StageReader, out_dir: str | Path, settings: RenderSettings, *, camera: Camera | None = None,
                 times: list[float] | None = None, video: str | Path | None = None, device=None,
                 progress: bool = True) -> list[Path]:
    """Render the stage's frames (default: all) into out_dir; returns the PNG files written."""
    from .progress import progress_bar

    times = reader.times() if times is None else times
    lower, upper = reader.box()
    solids = reader.solids()
    speed = default_speed_max(settings, lower, upper)
    if camera is None:
        camera = Camera.framing(lower, upper, aspect=settings.width / settings.height)
    renderer = Renderer(settings, device=device)
    sink = FrameSink(out_dir, video=video, fps=video_fps(reader, times), size=(settings.width, settings.height))
    try:
        with progress_bar(len(times), enabled=progress, desc=reader.path.stem) as bar:
            for i, t in enumerate(times):
                image = renderer.render(stage_look(reader.frame(t), settings, speed), camera, lower, upper, solids=solids)
                sink.write(i if math.isnan(t) else t, image)
                bar.update(1)
    finally:
        sink.close()
    return sink.written


class SimulationPreview:
    """Renders a Simulator's frames as it runs, straight from its device arrays (no copy to the host but the image).

    Colours, colour schemes and opacities come from the scene's materials through each particle's material id (and
    the per-material flags of settings), the colliders are drawn as solids, and the camera is the scene's or frames
    the domain.
    """

    def __init__(self, sim, settings: RenderSettings, out_dir: str | Path, *, camera: Camera | None = None,
                 video: str | Path | None = None):
        self.sim = sim
        scene = sim.scene
        self.lower, self.upper = scene.domain.lower, scene.domain.upper
        self.solids = [Solid.of(c) for c in scene.colliders]
        if camera is None:
            camera = Camera.framing(self.lower, self.upper, aspect=settings.width / settings.height)
        self.camera = camera
        g = float(np.linalg.norm(scene.simulation.gravity)) or 9.81
        fallback = default_speed_max(settings, self.lower, self.upper, g)  # the scene knows its gravity
        self.renderer = Renderer(replace(settings, speed_max=fallback), device=sim.device)
        n, d = sim.particle_count, sim.device
        palette, alpha, smax = material_look(settings, [scene.materials[name] for name in sim.material_names], fallback)
        ids = sim.material_ids()
        self.colors = wp.array(palette[ids], dtype=wp.vec3, device=d)
        self.radii = wp.full(n, sim.particle_radius, dtype=float, device=d)
        self.opacity = wp.array(alpha[ids], dtype=float, device=d)
        self.speed_max = wp.array(smax[ids], dtype=float, device=d)
        self.sink = FrameSink(out_dir, video=video, fps=scene.simulation.fps, size=(settings.width, settings.height))

    def __call__(self, sim):
        particles = Particles(sim.state.particle_x, self.radii, colors=self.colors, opacities=self.opacity,
                              velocities=sim.state.particle_v, speed_max=self.speed_max)
        self.sink.write(sim.frame, self.renderer.render(particles, self.camera, self.lower, self.upper, solids=self.solids))

    def close(self):
        self.sink.close()
