"""A headless particle renderer: spheres ray cast in Warp kernels (kernels/render.py), on the CPU backend or CUDA.

``Renderer.render(particles, camera, lower, upper, solids=...)`` draws one frame: every particle a sphere (exact
silhouette and depth, nearer ones hiding farther ones), shaded flat, diffuse or Blinn-Phong, coloured by its
material or by its speed (faster more transparent), composited front to back; solid colliders (boxes and spheres,
opaque, shaded like the particles), the container's edges, a checker floor and the particles' soft shadow on it.
The launches allocate nothing and never wait for the device; the image is read back at the end.

Screen-space binning: each sphere's exact bounding box is cut into 8 x 8 pixel tiles and one radix sort puts each
tile's spheres in depth order, so a pixel tests only the spheres that can cover it, nearest first, and stops as soon
as it is opaque. Brute force (every pixel against every sphere) would be ~10^11 tests at 1280 x 720 x 100k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ._warp import init_warp
from .kernels import render as rk

SHADINGS = {"flat": rk.SHADING_FLAT, "diffuse": rk.SHADING_DIFFUSE, "phong": rk.SHADING_PHONG}
COLOR_MODES = {"material": rk.COLOR_MATERIAL, "velocity": rk.COLOR_VELOCITY}
DEFAULT_COLOR = (0.2, 0.45, 0.9)  # water blue (linear RGB), for stages without displayColor
SOLID_COLOR = (0.45, 0.42, 0.4)  # colliders (linear RGB): the exporter's collider grey
SOLID_SHAPES = {"box": rk.SOLID_BOX, "sphere": rk.SOLID_SPHERE}
_SENTINEL = np.uint64(0xFFFFFFFFFFFFFFFF)  # sort key of an unused pair slot: after every tile


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: position and target [m], the world up direction, vertical field of view [degrees]."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0

    def axes(self):
        """(right, up, forward) unit vectors, shape (3,) each."""
        forward = np.asarray(self.target, float) - np.asarray(self.position, float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(self.up, float))
        if np.linalg.norm(right) < 1e-9:  # looking straight along up
            right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        return right, np.cross(right, forward), forward

    @staticmethod
    def framing(lower, upper, *, aspect: float, fov: float = 40.0, direction=(0.35, 0.45, 1.0), margin: float = 1.08):
        """A camera looking at the box (lower, upper) [m] from `direction`, as close as keeps all of it in view."""
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        center = 0.5 * (lower + upper)
        back = np.asarray(direction, float) / np.linalg.norm(direction)
        cam = Camera(tuple(center + back), tuple(center), fov=fov)
        right, up, _ = cam.axes()
        tan_y = math.tan(math.radians(fov) / 2.0)
        tan_x = tan_y * aspect
        corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1]) for z in (lower[2], upper[2])])
        rel = corners - center
        need = np.maximum(np.abs(rel @ right) / tan_x, np.abs(rel @ up) / tan_y) + rel @ back
        distance = margin * float(need.max())
        return Camera(tuple(center + back * distance), tuple(center), fov=fov)


@dataclass(frozen=True)
class RenderSettings:
    """How a frame looks. Colours are linear RGB; light points towards a directional light (normalised here).

    speed_max [m/s]: the speed at the fast end of the velocity scheme (None: sqrt(2 g H) of the box height H).
    alpha_min: opacity of the fastest particles in that scheme. shadow_softness: the penumbra's standard
    deviation [m] (None: 2 % of the box's largest side).

    Per material, by name (see pbf_warp.preview.material_look): material_schemes, pairs (material, "material" or
    "velocity"), colour that material's particles by its colour or by the velocity scheme whatever its own scheme;
    material_opacity, pairs (material, opacity in [0, 1]), draw them with that opacity.
    """

    width: int = 1280
    height: int = 720
    shading: str = "phong"
    color: str = "material"
    floor: bool = True
    shadow: bool = True
    container: bool = True
    speed_max: float | None = None
    alpha_min: float = 0.25
    light: tuple[float, float, float] = (-0.35, 1.0, 0.45)
    ambient: float = 0.3
    specular: float = 0.5
    shininess: float = 64.0
    edge_width_px: float = 1.5
    shadow_softness: float | None = None
    shadow_strength: float = 0.65
    tile_size: int = 8
    material_schemes: tuple[tuple[str, str], ...] = ()
    material_opacity: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError(f"resolution {self.width}x{self.height}: both sides must be at least 1 px")
        if self.shading not in SHADINGS:
            raise ValueError(f"shading {self.shading!r}: expected one of {', '.join(SHADINGS)}")
        if self.color not in COLOR_MODES:
            raise ValueError(f"color {self.color!r}: expected one of {', '.join(COLOR_MODES)}")
        if self.speed_max is not None and not self.speed_max > 0:
            raise ValueError(f"speed_max {self.speed_max}: must be positive")
        if not 0.0 <= self.alpha_min <= 1.0:
            raise ValueError(f"alpha_min {self.alpha_min}: must be in [0, 1]")
        if self.light[1] <= 0:
            raise ValueError(f"light {self.light}: must point upwards (positive y)")
        for name, scheme in self.material_schemes:
            if scheme not in COLOR_MODES:
                raise ValueError(f"color {name}={scheme}: expected one of {', '.join(COLOR_MODES)}")
        for name, alpha in self.material_opacity:
            if not 0.0 <= alpha <= 1.0:
                raise ValueError(f"opacity {name}={alpha}: must be in [0, 1]")


@dataclass
class Particles:
    """One frame of particles: positions [m] (N, 3); radii [m] (N,) or one number; colors, linear RGB, (N, 3) or
    (3,) or None for the default; opacities (N,) or one number or None (opaque); velocities [m/s] (N, 3) or None;
    speed_max [m/s] (N,) or one number or None: where positive, that particle is coloured by the velocity scheme
    at this speed whatever RenderSettings.color says (a material whose colour scheme is velocity), and its opacity
    is multiplied by the scheme's. Any of these may be Warp arrays already on the renderer's device (no copy).

    material_ids (N,) and material_names: which material each particle is (an index into the names), where known
    (a stage's materialId primvar); the renderer does not use them, the per-material look flags do."""

    positions: object
    radii: object
    colors: object = None
    opacities: object = None
    velocities: object = None
    speed_max: object = None
    material_ids: object = None
    material_names: tuple = ()


@dataclass(frozen=True)
class Solid:
    """An opaque solid drawn with the particles, e.g. a collider: a box (lower, upper [m], axis-aligned) or a
    sphere (center [m], radius [m])."""

    shape: str
    lower: tuple | None = None
    upper: tuple | None = None
    center: tuple | None = None
    radius: float | None = None

    def __post_init__(self):
        if self.shape not in SOLID_SHAPES:
            raise ValueError(f"solid shape {self.shape!r}: expected one of {', '.join(SOLID_SHAPES)}")

    @staticmethod
    def of(spec) -> "Solid":
        """A Solid from anything with the same fields, e.g. a scene's ColliderSpec."""
        if spec.shape == "sphere":
            return Solid("sphere", center=tuple(map(float, spec.center)), radius=float(spec.radius))
        return Solid("box", lower=tuple(map(float, spec.lower)), upper=tuple(map(float, spec.upper)))

    def corners(self):
        """The two arrays the kernel takes: (lower, upper) for a box, (center, (radius, 0, 0)) for a sphere."""
        if self.shape == "sphere":
            return tuple(self.center), (float(self.radius), 0.0, 0.0)
        return tuple(self.lower), tuple(self.upper)


def default_speed_max(settings: "RenderSettings", lower, upper, gravity: float = 9.81) -> float:
    """The speed [m/s] at the fast end of the velocity scheme: settings.speed_max, else sqrt(2 g H) of the box's
    height H [m] (the speed of a fall through it) under gravity g [m/s^2]."""
    return settings.speed_max or math.sqrt(2.0 * gravity * max(float(upper[1] - lower[1]), 1e-9))


def _box_edges(lower, upper):
    """The 12 edges of an axis-aligned box, shape (12, 2, 3)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    c = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)])
    return np.array([(c[k], c[k | (1 << a)]) for k in range(8) for a in range(3) if not (k >> a) & 1])


def _nice_step(length: float) -> float:
    """A round number (1, 2 or 5 times a power of ten) near length."""
    exp = math.floor(math.log10(length))
    return min((m * 10.0**exp for m in (1.0, 2.0, 5.0, 10.0)), key=lambda s: abs(math.log(s / length)))


class Renderer:
    """Renders frames of width x height on one device; buffers are allocated here and grown between frames only.

    After :meth:`render`, :meth:`depth` and :meth:`first_id` read back the view depth [m] of the nearest particle
    (or floor) and the index of the nearest particle per pixel (-1: none), shape (height, width).
    """

    SHADOW_CELLS = 256  # along the shadow grid's longer side

    def __init__(self, settings: RenderSettings | None = None, *, device=None):
        init_warp()
        self.settings = settings or RenderSettings()
        self.device = wp.get_device(device)
        s = self.settings
        self.tiles_x = -(-s.width // s.tile_size)
        self.tiles_y = -(-s.height // s.tile_size)
        self.tile_count = self.tiles_x * self.tiles_y
        self.tile_bits = max(1, (self.tile_count - 1).bit_length())
        d = self.device
        self.image_buf = wp.zeros((s.height, s.width, 3), dtype=wp.uint8, device=d)
        self.depth_buf = wp.zeros((s.height, s.width), dtype=float, device=d)
        self.id_buf = wp.zeros((s.height, s.width), dtype=int, device=d)
        self.tile_start = wp.zeros(self.tile_count, dtype=int, device=d)
        self.tile_end = wp.zeros(self.tile_count, dtype=int, device=d)
        self.pair_count = wp.zeros(1, dtype=int, device=d)
        self.edge_a = wp.zeros(1, dtype=wp.vec3, device=d)
        self.edge_b = wp.zeros(1, dtype=wp.vec3, device=d)
        self.solid_kind = wp.zeros(1, dtype=int, device=d)
        self.solid_a = wp.zeros(1, dtype=wp.vec3, device=d)
        self.solid_b = wp.zeros(1, dtype=wp.vec3, device=d)
        self.solid_rect = wp.zeros(1, dtype=wp.vec4, device=d)
        self.shadow = wp.zeros((1, 1), dtype=float, device=d)
        self.shadow_tmp = wp.zeros((1, 1), dtype=float, device=d)
        self.particle_count = -1
        self.capacity = 0
        self._staged, self._staged_constant = {}, {}
        self._view_key = None
        self.pairs_needed = 0

    # -- buffers
    def _reserve(self, n: int):
        d = self.device
        if n != self.particle_count:
            self.particle_count = n
            self.rgba = wp.zeros(max(n, 1), dtype=wp.vec4, device=d)
            self.zmin = wp.zeros(max(n, 1), dtype=float, device=d)
            self._staged, self._staged_constant = {}, {}
        if self.capacity < max(4 * n, 1024):
            self._grow(max(4 * n, 1024))

    def _grow(self, capacity: int):
        self.capacity = int(capacity)
        self.keys = wp.zeros(2 * self.capacity, dtype=wp.uint64, device=self.device)  # the sort needs 2x
        self.values = wp.zeros(2 * self.capacity, dtype=int, device=self.device)

    def _per_particle(self, name: str, value, n: int, dtype, default):
        """value as a Warp array of n entries on the device: a matching Warp array is used as it is, anything else
        (numpy, a list, one value for all) is copied into a buffer kept per name."""
        if isinstance(value, wp.array) and value.device == self.device and value.dtype == dtype and value.shape[0] == n:
            return value
        if isinstance(value, wp.array):
            value = value.numpy()
        width = 3 if dtype == wp.vec3 else 1
        arr = np.asarray(default if value is None else value, dtype=np.float32).reshape(-1, width)
        constant = tuple(arr[0].tolist()) if len(arr) == 1 else None  # one value for all: copied once, not per frame
        buf = self._staged.get(name)
        if buf is None:
            buf = self._staged[name] = wp.zeros(max(n, 1), dtype=dtype, device=self.device)
        elif constant is not None and self._staged_constant.get(name) == constant:
            return buf
        self._staged_constant[name] = constant
        if n:
            arr = np.ascontiguousarray(np.broadcast_to(arr, (n, width)))
            buf.assign(arr if width == 3 else arr[:, 0])
        return buf

    # -- per view (camera, box and solids): constants, the solids, the projected edges of the container and boxes
    def _view(self, camera: Camera, lower, upper, solids):
        s = self.settings
        solids = tuple(solids)
        key = (camera, tuple(map(float, lower)), tuple(map(float, upper)), solids)
        if key == self._view_key:
            return
        self._view_key = key
        right, up, forward = camera.axes()
        eye = np.asarray(camera.position, float)
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        diag = float(np.linalg.norm(upper - lower))
        cam = rk.RenderCamera()
        cam.eye, cam.right, cam.up, cam.forward = (wp.vec3(*map(float, v)) for v in (eye, right, up, forward))
        cam.focal_px = 0.5 * s.height / math.tan(math.radians(camera.fov) / 2.0)
        cam.width, cam.height = s.width, s.height
        cam.near = 1e-4 * diag
        self.cam = cam

        corners = _box_edges(lower, upper).reshape(-1, 3)
        depths = (corners - eye) @ forward
        lo = max(cam.near, float(depths.min()) - diag)
        hi = float(depths.max()) + diag
        light = np.asarray(s.light, float) / np.linalg.norm(s.light)
        look = rk.RenderLook()
        look.shading, look.color_mode = SHADINGS[s.shading], COLOR_MODES[s.color]
        look.light = wp.vec3(*light)
        look.ambient, look.specular, look.shininess = s.ambient, s.specular, s.shininess
        look.speed_max = default_speed_max(s, lower, upper)
        look.alpha_min = s.alpha_min
        look.tile_size, look.tiles_x, look.tiles_y = s.tile_size, self.tiles_x, self.tiles_y
        look.depth_lo, look.depth_scale = lo, 4294967040.0 / (hi - lo)
        look.floor, look.floor_y = int(s.floor), float(lower[1])
        look.checker = _nice_step(float((upper - lower).max()) / 8.0)
        look.floor_center = wp.vec3(float(0.5 * (lower[0] + upper[0])), float(lower[1]), float(0.5 * (lower[2] + upper[2])))
        look.floor_fade = 1.5 * float(np.linalg.norm((upper - lower)[[0, 2]]))
        look.edge_color = wp.vec3(0.08, 0.08, 0.1)
        look.edge_half_px = 0.5 * s.edge_width_px
        look.sky_top, look.sky_bottom = wp.vec3(0.42, 0.55, 0.75), wp.vec3(0.85, 0.88, 0.92)

        # the shadow grid covers the box's shadow on the floor, with room for the blur
        softness = s.shadow_softness or 0.02 * float((upper - lower).max())
        foot = np.array([[c[0] - (c[1] - lower[1]) / light[1] * light[0], c[2] - (c[1] - lower[1]) / light[1] * light[2]]
                         for c in corners])
        f_lo, f_hi = foot.min(0) - 3.0 * softness, foot.max(0) + 3.0 * softness
        cell = float((f_hi - f_lo).max()) / self.SHADOW_CELLS
        nx, nz = (int(math.ceil(e / cell)) + 1 for e in (f_hi - f_lo))
        look.shadow = int(s.shadow and s.floor)
        look.shadow_origin = wp.vec2(float(f_lo[0]), float(f_lo[1]))
        look.shadow_cell, look.shadow_nx, look.shadow_nz = cell, nx, nz
        look.shadow_strength = s.shadow_strength
        look.shadow_density = 3.0  # a layer of rest-lattice particles covers pi/4 of the floor: exp(-3 pi/4) ~ 10 % of the light passes
        self.shadow_sigma_cells = max(softness / cell, 0.5)
        if self.shadow.shape != (nz, nx):
            self.shadow = wp.zeros((nz, nx), dtype=float, device=self.device)
            self.shadow_tmp = wp.zeros((nz, nx), dtype=float, device=self.device)

        boxes = [(lower, upper)] if s.container else []
        boxes += [(b.lower, b.upper) for b in solids if b.shape == "box"]  # edges: a box's shape even in flat shading
        segments = [seg for box in boxes for seg in _box_edges(*box)]
        ends = [self._project_segment(a, b, eye, right, up, forward, cam) for a, b in segments]
        ends = [e for e in ends if e is not None]
        look.edge_count = len(ends)
        a = np.array([e[0] for e in ends] or [[0.0, 0.0, 1.0]], np.float32)
        b = np.array([e[1] for e in ends] or [[0.0, 0.0, 1.0]], np.float32)
        self.edge_a = wp.array(a, dtype=wp.vec3, device=self.device)
        self.edge_b = wp.array(b, dtype=wp.vec3, device=self.device)
        look.solid_count = len(solids)
        look.solid_color = wp.vec3(*SOLID_COLOR)
        ends = [b.corners() for b in solids] or [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))]
        self.solid_kind = wp.array([SOLID_SHAPES[b.shape] for b in solids] or [0], dtype=int, device=self.device)
        self.solid_a = wp.array(np.array([e[0] for e in ends], np.float32), dtype=wp.vec3, device=self.device)
        self.solid_b = wp.array(np.array([e[1] for e in ends], np.float32), dtype=wp.vec3, device=self.device)
        rects = [self._screen_rect(b, eye, right, up, forward, cam) for b in solids] or [(0.0, 0.0, 0.0, 0.0)]
        self.solid_rect = wp.array(np.array(rects, np.float32), dtype=wp.vec4, device=self.device)
        self.look = look

    @staticmethod
    def _screen_rect(solid: Solid, eye, right, up, forward, cam):
        """A screen rectangle (x0, y0, x1, y1) [px] that holds the solid's image: the extent of its bounding box's
        projected corners, a pixel wider; the whole screen (and more) if a corner is not in front of the camera."""
        if solid.shape == "sphere":
            c, r = np.asarray(solid.center, float), float(solid.radius)
            lo, hi = c - r, c + r
        else:
            lo, hi = np.asarray(solid.lower, float), np.asarray(solid.upper, float)
        corners = _box_edges(lo, hi).reshape(-1, 3) - eye
        z = corners @ forward
        if z.min() <= cam.near:
            return (-1e30, -1e30, 1e30, 1e30)
        sx = 0.5 * cam.width + (corners @ right) / z * cam.focal_px
        sy = 0.5 * cam.height - (corners @ up) / z * cam.focal_px
        return (sx.min() - 1.0, sy.min() - 1.0, sx.max() + 1.0, sy.max() + 1.0)

    @staticmethod
    def _project_segment(a, b, eye, right, up, forward, cam):
        """A world segment clipped to the near plane, as (screen x, screen y, 1 / depth) at both ends."""
        pa, pb = (np.array([(p - eye) @ right, (p - eye) @ up, (p - eye) @ forward]) for p in (a, b))
        near = 10.0 * cam.near
        if pa[2] < near and pb[2] < near:
            return None
        if pa[2] < near or pb[2] < near:
            t = (near - pa[2]) / (pb[2] - pa[2])
            q = pa + t * (pb - pa)
            pa, pb = (q, pb) if pa[2] < near else (pa, q)
        return [(0.5 * cam.width + p[0] / p[2] * cam.focal_px, 0.5 * cam.height - p[1] / p[2] * cam.focal_px, 1.0 / p[2])
                for p in (pa, pb)]

    # -- one frame
    def launch(self, particles: Particles, camera: Camera, lower, upper, *, solids=()):
        """Launch one frame's kernels (no read-back, no waiting); lower/upper: the container [m]; solids: Solid
        colliders, drawn opaque (boxes with their edges too)."""
        x = particles.positions
        n = len(x) if not isinstance(x, wp.array) else x.shape[0]
        self._reserve(n)
        self._view(camera, lower, upper, solids)
        with wp.ScopedDevice(self.device):
            x = self._per_particle("x", x, n, wp.vec3, None)
            r = self._per_particle("r", particles.radii, n, float, None)
            col = self._per_particle("color", particles.colors, n, wp.vec3, DEFAULT_COLOR)
            alpha = self._per_particle("alpha", particles.opacities, n, float, 1.0)
            vel = self._per_particle("v", particles.velocities, n, wp.vec3, (0.0, 0.0, 0.0))
            smax = self._per_particle("speed_max", particles.speed_max, n, float, 0.0)
            self.pair_count.zero_()
            self.keys.fill_(_SENTINEL)
            if n:
                wp.launch(rk.project_particles, n, [x, r, col, alpha, vel, smax, self.cam, self.look, self.capacity],
                          [self.rgba, self.zmin, self.pair_count, self.keys, self.values])
                wp.utils.radix_sort_pairs(self.keys, self.values, self.capacity, end_bit=32 + self.tile_bits)
            self.tile_start.zero_()
            self.tile_end.zero_()
            if n:
                wp.launch(rk.tile_ranges, self.capacity, [self.keys, self.capacity, self.tile_count],
                          [self.tile_start, self.tile_end])
            self.shadow.zero_()
            if self.look.shadow and n:
                wp.launch(rk.shadow_splat, n, [x, r, self.rgba, self.look], [self.shadow])
                wp.launch(rk.shadow_blur, self.shadow.shape, [self.shadow, self.shadow_sigma_cells, 1], [self.shadow_tmp])
                wp.launch(rk.shadow_blur, self.shadow.shape, [self.shadow_tmp, self.shadow_sigma_cells, 0], [self.shadow])
            s = self.settings
            wp.launch(rk.render_pixels, (s.height, s.width),
                      [self.cam, self.look, self.tile_start, self.tile_end, self.values, x, r, self.rgba, self.zmin,
                       self.edge_a, self.edge_b, self.solid_kind, self.solid_a, self.solid_b,
                       self.solid_rect, self.shadow],
                      [self.image_buf, self.depth_buf, self.id_buf])

    def render(self, particles: Particles, camera: Camera, lower, upper, *, solids=()) -> np.ndarray:
        """One frame as sRGB pixels, shape (height, width, 3), uint8.

        The pair buffer is sized from the previous frame; a frame that needed more is rendered again with room
        (the count is read with the image, so the kernel path itself never waits on the device).
        """
        self.launch(particles, camera, lower, upper, solids=solids)
        self.pairs_needed = int(self.pair_count.numpy()[0])
        if self.pairs_needed > self.capacity:
            self._grow(int(self.pairs_needed * 1.25) + 1024)
            self.launch(particles, camera, lower, upper, solids=solids)
        return self.image_buf.numpy().copy()  # on the CPU numpy() is a view of the buffer the next frame overwrites

    def depth(self) -> np.ndarray:
        """View depth [m] of the last frame's nearest particle or floor per pixel (1e30: sky), (height, width)."""
        return self.depth_buf.numpy().copy()

    def first_id(self) -> np.ndarray:
        """Index of the last frame's nearest particle per pixel, -1 where none, (height, width)."""
        return self.id_buf.numpy().copy()

