"""Reading particles, container and camera from a USD stage, and writing PNG frames, MP4 video and GIF.

Stages are read through pxr's composed API only (``Usd.Stage.Open`` and ``attribute.Get(time)``), so a stage whose
frames sit in one layer and one whose frames come from per-frame layers joined by value clips read the same.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .render import DEFAULT_COLOR, Camera, Particles, Solid

CONTAINER_NAMES = re.compile(r"(container|domain|tank)", re.IGNORECASE)
VIDEO_SUFFIXES = (".mp4", ".gif")


class StageError(ValueError):
    """A stage that cannot be rendered; the message names the file."""


@dataclass
class _PointsPrim:
    prim: object
    points: object  # UsdGeom.Points


class StageReader:
    """The particles of every UsdGeom.Points prim of a stage, frame by frame, with its container, colliders and
    camera."""

    def __init__(self, path: str | Path):
        from pxr import Tf, Usd, UsdGeom

        self.path = Path(path)
        if not self.path.is_file():
            raise StageError(f"{self.path}: no such file")
        try:
            self.stage = Usd.Stage.Open(str(self.path))
        except Tf.ErrorException as e:
            raise StageError(f"{self.path}: not a readable USD stage ({str(e).strip().splitlines()[-1]})") from None
        if self.stage is None:
            raise StageError(f"{self.path}: not a readable USD stage")
        self.prims = [_PointsPrim(p, UsdGeom.Points(p)) for p in self.stage.Traverse() if p.IsA(UsdGeom.Points)]
        if not self.prims:
            raise StageError(f"{self.path}: no UsdGeom.Points prim to render")
        self.fps = self.stage.GetFramesPerSecond() or self.stage.GetTimeCodesPerSecond() or 24.0

    def times(self) -> list[float]:
        """The time codes that hold particle positions (every prim's points samples, merged); [nan] if none is
        sampled, meaning the default value."""
        samples = sorted({t for p in self.prims for t in p.points.GetPointsAttr().GetTimeSamples()})
        return samples or [float("nan")]

    @staticmethod
    def _code(t: float):
        from pxr import Usd

        return Usd.TimeCode.Default() if np.isnan(t) else Usd.TimeCode(t)

    def frame(self, t: float) -> Particles:
        """All Points prims at time t, in world space, joined into one set of particles.

        Material ids come from an int primvar ``materialId`` whose ``customData.materialNames`` names them (as
        pbf-warp writes it), joined over the prims into one list of names; -1 where a prim has none."""
        from pxr import UsdGeom

        code = self._code(t)
        parts = []
        names: list[str] = []
        for p in self.prims:
            x = p.points.GetPointsAttr().Get(code)
            if x is None or len(x) == 0:
                continue
            x = np.asarray(x, dtype=np.float64)
            n = len(x)
            v = p.points.GetVelocitiesAttr().Get(code)
            v = np.asarray(v, dtype=np.float64) if v is not None and len(v) == n else np.zeros((n, 3))
            w = p.points.GetWidthsAttr().Get(code)
            r = 0.5 * _per_point(w, n, None)
            if r is None:
                r = np.full(n, 0.5 * self._fallback_width(x))
            api = UsdGeom.PrimvarsAPI(p.prim)
            color = _per_point(_primvar(api, "displayColor", code), n, None, width=3)
            alpha = _per_point(_primvar(api, "displayOpacity", code), n, None)
            ids = np.full(n, -1, np.int64)
            mat = api.GetPrimvar("materialId")
            local = mat.GetAttr().GetCustomDataByKey("materialNames") if mat else None
            raw = _per_point(_primvar(api, "materialId", code), n, None) if local else None
            if raw is not None:
                for k, name in enumerate(local):
                    if name not in names:
                        names.append(name)
                    ids[raw == k] = names.index(name)
            m = np.asarray(UsdGeom.Xformable(p.prim).ComputeLocalToWorldTransform(code), dtype=np.float64)
            if not np.allclose(m, np.eye(4)):
                x = x @ m[:3, :3] + m[3, :3]
                v = v @ m[:3, :3]
                r = r * abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)
            parts.append((x, r, np.broadcast_to(DEFAULT_COLOR if color is None else color, (n, 3)),
                          np.ones(n) if alpha is None else alpha, v, ids))
        if not parts:
            return Particles(np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
        x, r, c, a, v = (np.concatenate([part[k] for part in parts]).astype(np.float32) for k in range(5))
        ids = np.concatenate([part[5] for part in parts]).astype(np.int32)
        return Particles(x, r, colors=c, opacities=a, velocities=v, material_ids=ids, material_names=tuple(names))

    def material_names(self) -> tuple[str, ...]:
        """The names of the materials of the first frame's particles (empty if the stage names none)."""
        return self.frame(self.times()[0]).material_names

    def solids(self) -> list[Solid]:
        """The stage's visible UsdGeom.Cube and UsdGeom.Sphere prims but the container (pbf-warp writes its
        colliders as /World/Colliders/Box_<i> and Sphere_<i>), as Solids in world space: a cube by its
        axis-aligned world bounds, a sphere by its centre and its radius times the transform's scale."""
        from pxr import Gf, Usd, UsdGeom

        code = Usd.TimeCode.Default()
        cache = UsdGeom.BBoxCache(code, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render, UsdGeom.Tokens.proxy])
        solids = []
        for prim in self.stage.Traverse():
            if CONTAINER_NAMES.search(prim.GetName()) or not (prim.IsA(UsdGeom.Cube) or prim.IsA(UsdGeom.Sphere)):
                continue
            if UsdGeom.Imageable(prim).ComputeVisibility(code) == UsdGeom.Tokens.invisible:
                continue
            if prim.IsA(UsdGeom.Cube):
                rng = cache.ComputeWorldBound(prim).ComputeAlignedRange()
                if not rng.IsEmpty():
                    lo, hi = (tuple(map(float, v)) for v in (rng.GetMin(), rng.GetMax()))
                    solids.append(Solid("box", lower=lo, upper=hi))
            else:
                m = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(code)
                scale = abs(np.linalg.det(np.asarray(m, float)[:3, :3])) ** (1.0 / 3.0)
                radius = UsdGeom.Sphere(prim).GetRadiusAttr().Get(code)
                center = m.Transform(Gf.Vec3d(0.0, 0.0, 0.0))
                solids.append(Solid("sphere", center=tuple(map(float, center)), radius=float(radius) * scale))
        return solids

    def _fallback_width(self, x) -> float:
        return float(np.linalg.norm(x.max(0) - x.min(0))) / 200.0 or 0.01

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The container (lower, upper) [m]: the world bounds of a prim named like container, domain or tank if
        the stage has one, else the particles' extent over all frames."""
        from pxr import Usd, UsdGeom

        cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render,
                                                           UsdGeom.Tokens.proxy, UsdGeom.Tokens.guide])
        for prim in self.stage.Traverse():
            if CONTAINER_NAMES.search(prim.GetName()) and prim.IsA(UsdGeom.Imageable) and not prim.IsA(UsdGeom.Points):
                rng = cache.ComputeWorldBound(prim).ComputeAlignedRange()
                if not rng.IsEmpty():
                    return np.array(rng.GetMin(), float), np.array(rng.GetMax(), float)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for p in self.prims:
            attr = p.points.GetExtentAttr()
            samples = attr.GetTimeSamples() or [float("nan")]
            for t in samples:
                e = attr.Get(self._code(t))
                if e is not None and len(e) == 2:
                    lo, hi = np.minimum(lo, np.array(e[0], float)), np.maximum(hi, np.array(e[1], float))
        if not np.all(np.isfinite(lo)):
            f = self.frame(self.times()[0])
            if len(f.positions) == 0:
                raise StageError(f"{self.path}: the particles have no positions")
            lo, hi = f.positions.min(0) - f.radii.max(), f.positions.max(0) + f.radii.max()
        hi = np.maximum(hi, lo + 1e-6)
        return lo, hi

    def camera(self, path: str | None = None, *, fov: float | None = None) -> Camera | None:
        """The camera at prim `path`, or the stage's first UsdGeom.Camera; None if there is none (and no path)."""
        from pxr import Gf, Usd, UsdGeom

        if path is not None:
            prim = self.stage.GetPrimAtPath(path)
            if not prim or not prim.IsA(UsdGeom.Camera):
                raise StageError(f"{self.path}: {path}: no camera prim there")
        else:
            prim = next((p for p in self.stage.Traverse() if p.IsA(UsdGeom.Camera)), None)
            if prim is None:
                return None
        gf = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode(self.times()[0]) if not np.isnan(self.times()[0]) else Usd.TimeCode.Default())
        m = gf.transform
        eye = m.Transform(Gf.Vec3d(0, 0, 0))
        forward = m.TransformDir(Gf.Vec3d(0, 0, -1))
        up = m.TransformDir(Gf.Vec3d(0, 1, 0))
        return Camera(tuple(eye), tuple(eye + forward), tuple(up), fov or gf.GetFieldOfView(Gf.Camera.FOVVertical))


def _primvar(api, name: str, code):
    pv = api.GetPrimvar(name)
    if not pv or not pv.HasValue():
        return None
    return pv.ComputeFlattened(code)


def _per_point(value, n: int, default, width: int = 1):
    """A USD array as n entries: one value (constant) is broadcast, n values are kept, anything else is default."""
    if value is None or len(value) == 0:
        return default
    arr = np.asarray(value, dtype=np.float64).reshape(len(value), -1) if width > 1 else np.asarray(value, np.float64)
    if len(arr) == 1:
        return np.broadcast_to(arr[0], (n, width) if width > 1 else (n,)).copy()
    return arr if len(arr) == n else default


# ----------------------------------------------------------------------------------------------------------
# writing


def write_png(path: str | Path, image: np.ndarray):
    import imageio.v3 as iio

    iio.imwrite(path, image, extension=".png")


class VideoWriter:
    """Frames into an MP4 (H.264 via imageio-ffmpeg) or an animated GIF (Pillow), at fps frames per second.

    A GIF plays in real time: its delays are whole centiseconds and browsers slow down anything under 20 ms, so
    above 50 fps only every k-th frame is kept (k = ceil(fps / 50)); Pillow also merges identical consecutive frames
    into one longer frame.
    """

    GIF_MAX_FPS = 50.0

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]):
        self.path, self.fps, self.size = Path(path), float(fps), size
        self.count = 0
        self._frames = []
        self._gen = None
        if self.path.suffix.lower() == ".mp4":
            import imageio_ffmpeg

            self._gen = imageio_ffmpeg.write_frames(
                str(self.path), size, fps=self.fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
                quality=8, macro_block_size=1, ffmpeg_log_level="error")
            self._gen.send(None)

    @staticmethod
    def check(path: str | Path, width: int, height: int) -> str | None:
        """Why path cannot take a video of width x height, or None."""
        suffix = Path(path).suffix.lower()
        if suffix not in VIDEO_SUFFIXES:
            return f"expected a {' or '.join(VIDEO_SUFFIXES)} file"
        if suffix == ".mp4" and (width % 2 or height % 2):
            return f"H.264 needs an even width and height, got {width}x{height}"
        return None

    def write(self, image: np.ndarray):
        if self._gen is not None:
            self._gen.send(np.ascontiguousarray(image))
        elif self.count % self._gif_every == 0:
            self._frames.append(image)
        self.count += 1

    @property
    def _gif_every(self) -> int:
        return max(1, math.ceil(self.fps / self.GIF_MAX_FPS - 1e-9))

    def close(self):
        if self._gen is not None:
            self._gen.close()
            self._gen = None
        elif self._frames:
            from PIL import Image

            frames = [Image.fromarray(f) for f in self._frames]
            frames[0].save(self.path, save_all=True, append_images=frames[1:], duration=round(1000.0 * self._gif_every / self.fps),
                           loop=0, optimize=True)
            self._frames = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
