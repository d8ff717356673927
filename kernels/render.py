# Particle renderer: spheres ray cast per pixel over screen-space tiles, composited front to back in depth order.
#
# Pipeline (launched by pbf_warp.render.Renderer, one frame):
#   1. project_particles   each sphere's exact screen bounding box, the tiles it overlaps, a (tile, depth) key per
#                          overlapped tile; colour and opacity from the material or from the speed scheme
#   2. radix sort of the keys (wp.utils.radix_sort_pairs): per tile, particles in order of nearest possible depth
#   3. tile_ranges         where each tile's run of keys starts and ends
#   4. shadow_splat, shadow_blur  the particles' shadow on the floor: projected area along the light, blurred
#   5. render_pixels       per pixel: the nearest solid collider (box or sphere), else the floor (checker, soft
#                          shadow) or the sky, as the opaque background; a ray against its tile's spheres in depth
#                          order, a small sorted buffer of hits so that overlapping spheres composite in the order
#                          the ray meets them, and the container edges
#
# Depth is view depth z (distance along the camera's forward axis) [m]. A sphere of centre depth z_c and radius r
# has every point at z >= z_c - r, so a hit buffered at depth z_h is final once the next sphere in the tile's
# order has z_c - r >= z_h: opaque spheres give the exact nearest hit, translucent ones composite in ray order.
# Colours are linear RGB; render_pixels writes sRGB-encoded 8-bit pixels.

import warp as wp

SHADING_FLAT = wp.constant(0)
SHADING_DIFFUSE = wp.constant(1)
SHADING_PHONG = wp.constant(2)
COLOR_MATERIAL = wp.constant(0)
COLOR_VELOCITY = wp.constant(1)
SOLID_BOX = wp.constant(0)
SOLID_SPHERE = wp.constant(1)
HIT_EDGE = wp.constant(-1)  # index of a container edge in the hit buffer
BUFFER_SIZE = wp.constant(4)  # hits held per pixel while their order is not yet final
MIN_TRANSMITTANCE = wp.constant(1.0 / 512.0)  # a pixel this opaque is finished


@wp.struct
class RenderCamera:
    """A pinhole camera: position [m], orthonormal right / up / forward axes, pixel grid."""

    eye: wp.vec3
    right: wp.vec3
    up: wp.vec3
    forward: wp.vec3
    focal_px: float  # (height / 2) / tan(fov_y / 2) [px]
    width: int
    height: int
    near: float  # spheres nearer than this are not drawn [m]


@wp.struct
class RenderLook:
    """Everything about the look of a frame that is not a particle or the camera."""

    shading: int  # SHADING_FLAT, SHADING_DIFFUSE or SHADING_PHONG
    color_mode: int  # COLOR_MATERIAL (each particle's colour, or its own velocity scheme) or COLOR_VELOCITY (all)
    light: wp.vec3  # unit vector towards a directional light
    ambient: float  # [0, 1]
    specular: float  # Blinn-Phong specular weight [0, 1]
    shininess: float  # Blinn-Phong exponent
    speed_max: float  # speed [m/s] at the fast end of the velocity scheme
    alpha_min: float  # opacity of the fastest particles in the velocity scheme
    tile_size: int  # [px]
    tiles_x: int
    tiles_y: int
    depth_lo: float  # depth range [m] quantised into the sort key
    depth_scale: float  # [1/m]
    floor: int  # 1: draw the floor
    floor_y: float  # [m]
    checker: float  # floor checker square [m]
    floor_center: wp.vec3  # the floor fades into the sky away from here [m]
    floor_fade: float  # ... starting at this distance [m]
    edge_color: wp.vec3
    edge_half_px: float  # half the container edge's width [px]
    edge_count: int
    solid_count: int  # solid colliders (boxes and spheres)
    solid_color: wp.vec3
    shadow: int  # 1: darken the floor by the particles' shadow
    shadow_origin: wp.vec2  # (x, z) of the shadow grid's first cell centre [m]
    shadow_cell: float  # [m]
    shadow_nx: int
    shadow_nz: int
    shadow_strength: float  # [0, 1]
    shadow_density: float  # optical depth of a cell fully covered by opaque particles [-]
    sky_top: wp.vec3
    sky_bottom: wp.vec3


@wp.func
def speed_color(s: float):
    """The velocity scheme: slow deep blue, through azure, to fast near-white; s = speed / speed_max in [0, 1]."""
    slow = wp.vec3(0.02, 0.12, 0.50)
    mid = wp.vec3(0.05, 0.45, 0.95)
    fast = wp.vec3(0.80, 0.95, 1.00)
    if s < 0.5:
        return wp.lerp(slow, mid, 2.0 * s)
    return wp.lerp(mid, fast, 2.0 * s - 1.0)


@wp.func
def tangent_extent(c_side: float, c_depth: float, r: float, focal_px: float, half_px: float, sign: float):
    """Screen coordinate [px] of the two planes through the camera's axis that touch a sphere: (lo, hi).

    In the plane of one screen axis and the view axis, the sphere's centre is at angle theta from the view axis and
    subtends delta = asin(r / distance); its silhouette spans tan(theta -/+ delta) exactly, also far off axis.
    """
    dist = wp.sqrt(c_side * c_side + c_depth * c_depth)
    theta = wp.atan2(c_side, c_depth)
    delta = wp.asin(wp.min(r / dist, 1.0))
    a = wp.clamp(theta - delta, -1.5, 1.5)
    b = wp.clamp(theta + delta, -1.5, 1.5)
    pa = half_px + sign * wp.tan(a) * focal_px
    pb = half_px + sign * wp.tan(b) * focal_px
    return wp.vec2(wp.min(pa, pb), wp.max(pa, pb))


@wp.kernel
def project_particles(
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    color: wp.array(dtype=wp.vec3),
    opacity: wp.array(dtype=float),
    velocity: wp.array(dtype=wp.vec3),
    speed_max: wp.array(dtype=float),
    cam: RenderCamera,
    look: RenderLook,
    capacity: int,
    # outputs
    particle_rgba: wp.array(dtype=wp.vec4),
    particle_zmin: wp.array(dtype=float),
    pair_count: wp.array(dtype=int),
    keys: wp.array(dtype=wp.uint64),
    values: wp.array(dtype=int),
):
    """Colour, opacity and nearest depth of each particle, and a sort key (tile << 32 | depth) per tile it covers.

    Colour: the particle's own, or the velocity scheme where speed_max[i] > 0 (at that speed [m/s]) or where
    look.color_mode is COLOR_VELOCITY (at look.speed_max); the scheme's opacity multiplies the particle's.

    Slots in keys/values are reserved with an atomic counter; a frame that needs more than `capacity` pairs writes
    none of the overflowing particle's and leaves the total in pair_count, for the host to grow the buffers.
    """
    i = wp.tid()
    c = x[i]
    r = radius[i]
    rgb = color[i]
    a = opacity[i]
    smax = speed_max[i]
    if look.color_mode == COLOR_VELOCITY:
        smax = look.speed_max
    if smax > 0.0:
        s = wp.clamp(wp.length(velocity[i]) / smax, 0.0, 1.0)
        rgb = speed_color(s)
        a = a * (1.0 - (1.0 - look.alpha_min) * s)
    particle_rgba[i] = wp.vec4(rgb[0], rgb[1], rgb[2], a)
    rel = c - cam.eye
    cx = wp.dot(rel, cam.right)
    cy = wp.dot(rel, cam.up)
    cz = wp.dot(rel, cam.forward)
    particle_zmin[i] = cz - r
    if cz - r <= cam.near or a <= 0.0 or r <= 0.0:
        return
    ex = tangent_extent(cx, cz, r, cam.focal_px, 0.5 * float(cam.width), 1.0)
    ey = tangent_extent(cy, cz, r, cam.focal_px, 0.5 * float(cam.height), -1.0)
    if ex[1] < 0.0 or ey[1] < 0.0 or ex[0] >= float(cam.width) or ey[0] >= float(cam.height):
        return
    ts = float(look.tile_size)
    tx0 = wp.clamp(int(wp.floor(ex[0] / ts)), 0, look.tiles_x - 1)
    tx1 = wp.clamp(int(wp.floor(ex[1] / ts)), 0, look.tiles_x - 1)
    ty0 = wp.clamp(int(wp.floor(ey[0] / ts)), 0, look.tiles_y - 1)
    ty1 = wp.clamp(int(wp.floor(ey[1] / ts)), 0, look.tiles_y - 1)
    count = (tx1 - tx0 + 1) * (ty1 - ty0 + 1)
    base = wp.atomic_add(pair_count, 0, count)
    if base + count > capacity:
        return
    zq = wp.uint64(wp.clamp((cz - r - look.depth_lo) * look.depth_scale, 0.0, 4294967040.0))
    k = base
    for ty in range(ty0, ty1 + 1):
        for tx in range(tx0, tx1 + 1):
            keys[k] = (wp.uint64(ty * look.tiles_x + tx) << wp.uint64(32)) | zq
            values[k] = i
            k += 1


@wp.kernel
def tile_ranges(
    keys: wp.array(dtype=wp.uint64),
    count: int,
    tile_count: int,
    # outputs
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
):
    """After the sort, where each tile's run of keys begins and ends (tiles without particles keep 0, 0)."""
    k = wp.tid()
    tile = int(keys[k] >> wp.uint64(32))
    if tile >= tile_count:
        return
    if k == 0:
        tile_start[tile] = 0
    elif int(keys[k - 1] >> wp.uint64(32)) != tile:
        tile_start[tile] = k
    if k == count - 1:
        tile_end[tile] = k + 1
    elif int(keys[k + 1] >> wp.uint64(32)) != tile:
        tile_end[tile] = k + 1


@wp.func
def floor_point(p: wp.vec3, light: wp.vec3, floor_y: float):
    """Where the shadow of p falls on the floor, along the light: (x, z) [m]."""
    s = (p[1] - floor_y) / wp.max(light[1], 1.0e-3)
    return wp.vec2(p[0] - s * light[0], p[2] - s * light[2])


@wp.kernel
def shadow_splat(
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    particle_rgba: wp.array(dtype=wp.vec4),
    look: RenderLook,
    # outputs
    grid: wp.array2d(dtype=float),
):
    """Optical depth on the floor, so that exp(-grid) is the light that reaches it: each particle adds
    shadow_density times its opacity times the fraction of a cell its cross-section covers, at its shadow point.

    A particle smaller than a cell is deposited bilinearly (pi r^2 / cell^2); a larger one fills the cells whose
    centres its disc covers.
    """
    i = wp.tid()
    q = floor_point(x[i], look.light, look.floor_y)
    u = (q[0] - look.shadow_origin[0]) / look.shadow_cell
    v = (q[1] - look.shadow_origin[1]) / look.shadow_cell
    r_cells = radius[i] / look.shadow_cell
    amount = look.shadow_density * particle_rgba[i][3]
    if r_cells < 1.0:
        iu = int(wp.floor(u))
        iv = int(wp.floor(v))
        fu = u - float(iu)
        fv = v - float(iv)
        amount = amount * 3.14159265 * r_cells * r_cells
        for dv in range(2):
            for du in range(2):
                gu = iu + du
                gv = iv + dv
                if gu >= 0 and gu < look.shadow_nx and gv >= 0 and gv < look.shadow_nz:
                    w = wp.where(du == 0, 1.0 - fu, fu) * wp.where(dv == 0, 1.0 - fv, fv)
                    wp.atomic_add(grid, gv, gu, amount * w)
    else:
        reach = int(wp.ceil(r_cells))
        cu = int(wp.round(u))
        cv = int(wp.round(v))
        for gv in range(wp.max(cv - reach, 0), wp.min(cv + reach + 1, look.shadow_nz)):
            for gu in range(wp.max(cu - reach, 0), wp.min(cu + reach + 1, look.shadow_nx)):
                ou = float(gu) - u
                ov = float(gv) - v
                if ou * ou + ov * ov <= r_cells * r_cells:
                    wp.atomic_add(grid, gv, gu, amount)


@wp.kernel
def shadow_blur(
    src: wp.array2d(dtype=float),
    sigma_cells: float,
    along_x: int,
    # outputs
    dst: wp.array2d(dtype=float),
):
    """One pass of a separable Gaussian blur (standard deviation sigma_cells) along x or z: the penumbra."""
    j, i = wp.tid()
    reach = int(wp.ceil(3.0 * sigma_cells))
    total = float(0.0)
    weight = float(0.0)
    for k in range(-reach, reach + 1):
        a = j
        b = i + k
        if along_x == 0:
            a = j + k
            b = i
        if a >= 0 and a < src.shape[0] and b >= 0 and b < src.shape[1]:
            w = wp.exp(-0.5 * float(k * k) / (sigma_cells * sigma_cells))
            total += w * src[a, b]
            weight += w
        else:
            weight += wp.exp(-0.5 * float(k * k) / (sigma_cells * sigma_cells))
    dst[j, i] = total / weight


@wp.func
def srgb(c: float):
    """Linear [0, 1] to the sRGB transfer curve."""
    c = wp.clamp(c, 0.0, 1.0)
    if c <= 0.0031308:
        return 12.92 * c
    return 1.055 * wp.pow(c, 1.0 / 2.4) - 0.055


@wp.func
def shade_surface(base: wp.vec3, n: wp.vec3, view: wp.vec3, look: RenderLook):
    """flat: the colour; diffuse: ambient + Lambert; phong: Blinn-Phong, Lambert plus (n . h)^shininess in white."""
    if look.shading == SHADING_FLAT:
        return base
    ndl = wp.max(wp.dot(n, look.light), 0.0)
    rgb = base * (look.ambient + (1.0 - look.ambient) * ndl)
    if look.shading == SHADING_PHONG:
        h = wp.normalize(look.light + view)
        spec = wp.pow(wp.max(wp.dot(n, h), 0.0), look.shininess)
        rgb = rgb + wp.vec3(look.specular * spec)
    return rgb


@wp.func
def composite(acc: wp.vec4, rgb: wp.vec3, a: float):
    """Front-to-back 'over': acc = (colour so far, transmittance so far)."""
    t = acc[3]
    return wp.vec4(acc[0] + t * a * rgb[0], acc[1] + t * a * rgb[1], acc[2] + t * a * rgb[2], t * (1.0 - a))


@wp.func
def hit_layer(
    acc: wp.vec4,
    idx: int,
    z: float,
    d: wp.vec3,
    cos_f: float,
    edge_alpha: float,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    particle_rgba: wp.array(dtype=wp.vec4),
    cam: RenderCamera,
    look: RenderLook,
):
    """Composite one buffered hit: a sphere (shaded at its hit point) or a container edge (idx == HIT_EDGE)."""
    if idx == HIT_EDGE:
        return composite(acc, look.edge_color, edge_alpha)
    p = cam.eye + d * (z / cos_f)
    n = wp.normalize(p - x[idx])
    rgba = particle_rgba[idx]
    rgb = shade_surface(wp.vec3(rgba[0], rgba[1], rgba[2]), n, -d, look)
    return composite(acc, rgb, rgba[3])


@wp.func
def nearest_edge(edge_a: wp.array(dtype=wp.vec3), edge_b: wp.array(dtype=wp.vec3), px: wp.vec2, look: RenderLook):
    """The container edge under pixel centre px: (view depth [m], coverage in [0, 1]); coverage 0 if none.

    Edges are clipped and projected on the host: (screen x, screen y, 1 / depth) at both ends; 1/depth is linear
    in screen space, so the depth along a projected segment is exact.
    """
    best_z = float(1.0e30)
    best_a = float(0.0)
    reach = look.edge_half_px + 0.5  # no coverage beyond this distance [px]
    for e in range(look.edge_count):
        a = edge_a[e]
        b = edge_b[e]
        if px[0] < wp.min(a[0], b[0]) - reach or px[0] > wp.max(a[0], b[0]) + reach:
            continue
        if px[1] < wp.min(a[1], b[1]) - reach or px[1] > wp.max(a[1], b[1]) + reach:
            continue
        ab = wp.vec2(b[0] - a[0], b[1] - a[1])
        ap = wp.vec2(px[0] - a[0], px[1] - a[1])
        len2 = wp.dot(ab, ab)
        s = float(0.0)
        if len2 > 0.0:
            s = wp.clamp(wp.dot(ap, ab) / len2, 0.0, 1.0)
        dist = wp.length(ap - ab * s)
        cover = wp.clamp(reach - dist, 0.0, 1.0)
        if cover > 0.0:
            z = 1.0 / wp.lerp(a[2], b[2], s)
            if z < best_z:
                best_z = z
                best_a = cover
    return wp.vec2(best_z, best_a)


@wp.func
def nearest_solid(
    d: wp.vec3,
    px: wp.vec2,
    cam: RenderCamera,
    look: RenderLook,
    solid_kind: wp.array(dtype=int),
    solid_a: wp.array(dtype=wp.vec3),
    solid_b: wp.array(dtype=wp.vec3),
    solid_rect: wp.array(dtype=wp.vec4),
):
    """The nearest solid collider on the ray from the eye along d: (distance along the ray [m], outward normal);
    distance 1e30 if none. A box (SOLID_BOX, corners a and b) is cut by the slab method: the ray is inside the
    box between the largest entry and the smallest exit of the three axis slabs. A sphere (SOLID_SPHERE, centre a,
    radius b[0]) as the particles are. Solids that hold the eye are not drawn. solid_rect: each solid's screen
    rectangle (x0, y0, x1, y1) [px], or one holding the screen; a pixel centre px outside it skips the solid."""
    best = float(1.0e30)
    normal = wp.vec3(0.0)
    for k in range(look.solid_count):
        rect = solid_rect[k]
        if px[0] < rect[0] or px[1] < rect[1] or px[0] > rect[2] or px[1] > rect[3]:
            continue
        a = solid_a[k]
        b = solid_b[k]
        if solid_kind[k] == SOLID_SPHERE:
            rel = a - cam.eye
            tb = wp.dot(rel, d)
            perp = rel - d * tb
            disc = b[0] * b[0] - wp.dot(perp, perp)
            if disc >= 0.0 and wp.dot(rel, rel) > b[0] * b[0]:
                t = tb - wp.sqrt(disc)
                if t > 0.0 and t < best:
                    best = t
                    normal = wp.normalize(cam.eye + d * t - a)
        else:
            t_in = float(-1.0e30)
            t_out = float(1.0e30)
            axis = int(0)
            for c in range(3):
                dc = d[c]
                if wp.abs(dc) < 1.0e-12:
                    dc = 1.0e-12
                t0 = (a[c] - cam.eye[c]) / dc
                t1 = (b[c] - cam.eye[c]) / dc
                lo = wp.min(t0, t1)
                if lo > t_in:
                    t_in = lo
                    axis = c
                t_out = wp.min(t_out, wp.max(t0, t1))
            if t_in <= t_out and t_in > 0.0 and t_in < best:
                best = t_in
                normal = wp.vec3(0.0)
                normal[axis] = wp.where(d[axis] > 0.0, -1.0, 1.0)
    return best, normal


@wp.func
def background(d: wp.vec3, cam: RenderCamera, look: RenderLook, shadow: wp.array2d(dtype=float)):
    """Floor (checker, lit, in the particles' soft shadow, fading out with distance) or sky; rgb and floor depth."""
    sky = wp.lerp(look.sky_bottom, look.sky_top, wp.clamp(0.5 + d[1], 0.0, 1.0))
    if look.floor == 0 or d[1] >= 0.0 or cam.eye[1] <= look.floor_y:
        return wp.vec4(sky[0], sky[1], sky[2], 1.0e30)
    t = (look.floor_y - cam.eye[1]) / d[1]
    p = cam.eye + d * t
    cx = int(wp.floor(p[0] / look.checker))
    cz = int(wp.floor(p[2] / look.checker))
    tone = wp.where((cx + cz) % 2 == 0, 0.62, 0.52)
    light = look.ambient + (1.0 - look.ambient) * wp.max(look.light[1], 0.0)
    if look.shadow != 0:
        u = (p[0] - look.shadow_origin[0]) / look.shadow_cell
        v = (p[2] - look.shadow_origin[1]) / look.shadow_cell
        iu = int(wp.floor(u))
        iv = int(wp.floor(v))
        fu = u - float(iu)
        fv = v - float(iv)
        depth = float(0.0)
        for dv in range(2):
            for du in range(2):
                gu = iu + du
                gv = iv + dv
                if gu >= 0 and gu < look.shadow_nx and gv >= 0 and gv < look.shadow_nz:
                    depth += shadow[gv, gu] * wp.where(du == 0, 1.0 - fu, fu) * wp.where(dv == 0, 1.0 - fv, fv)
        lit = 1.0 - look.shadow_strength * (1.0 - wp.exp(-depth))
        light = look.ambient + (light - look.ambient) * lit
    rgb = wp.vec3(tone * light)
    fade = wp.clamp((wp.length(p - look.floor_center) - look.floor_fade) / look.floor_fade, 0.0, 1.0)
    rgb = wp.lerp(rgb, sky, fade)
    return wp.vec4(rgb[0], rgb[1], rgb[2], t * wp.dot(d, cam.forward))


@wp.kernel
def render_pixels(
    cam: RenderCamera,
    look: RenderLook,
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
    values: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    particle_rgba: wp.array(dtype=wp.vec4),
    particle_zmin: wp.array(dtype=float),
    edge_a: wp.array(dtype=wp.vec3),
    edge_b: wp.array(dtype=wp.vec3),
    solid_kind: wp.array(dtype=int),
    solid_a: wp.array(dtype=wp.vec3),
    solid_b: wp.array(dtype=wp.vec3),
    solid_rect: wp.array(dtype=wp.vec4),
    shadow: wp.array2d(dtype=float),
    # outputs
    image: wp.array3d(dtype=wp.uint8),
    depth: wp.array2d(dtype=float),
    first_id: wp.array2d(dtype=int),
):
    """One pixel: ray cast against its tile's spheres in depth order, composite, write sRGB, depth and first id.

    depth: view depth [m] of the nearest particle hit, or of the collider or floor behind; 1e30 for the sky.
    first_id: the index of the nearest particle hit, -1 if none.
    """
    py, px = wp.tid()
    sx = (float(px) + 0.5 - 0.5 * float(cam.width)) / cam.focal_px
    sy = (0.5 * float(cam.height) - float(py) - 0.5) / cam.focal_px
    d = wp.normalize(cam.forward + cam.right * sx + cam.up * sy)
    cos_f = wp.dot(d, cam.forward)
    bg = background(d, cam, look, shadow)
    pc = wp.vec2(float(px) + 0.5, float(py) + 0.5)
    t_solid, n_solid = nearest_solid(d, pc, cam, look, solid_kind, solid_a, solid_b, solid_rect)
    if t_solid < 1.0e29 and t_solid * cos_f < bg[3]:  # a collider in front of the floor or sky
        c = shade_surface(look.solid_color, n_solid, -d, look)
        bg = wp.vec4(c[0], c[1], c[2], t_solid * cos_f)
    z_cap = bg[3]  # the floor and the colliders are opaque: nothing behind them is seen

    buf_z = wp.vec4(0.0)
    buf_i = wp.vec4i(0)
    count = int(0)
    edge = nearest_edge(edge_a, edge_b, pc, look)
    if edge[1] > 0.0 and edge[0] < z_cap * 1.0001:
        buf_z[0] = edge[0]
        buf_i[0] = HIT_EDGE
        count = 1
    acc = wp.vec4(0.0, 0.0, 0.0, 1.0)
    near_z = float(1.0e30)
    near_id = int(-1)

    tile = (py / look.tile_size) * look.tiles_x + px / look.tile_size
    k = tile_start[tile]
    end = tile_end[tile]
    while k < end and acc[3] > MIN_TRANSMITTANCE:
        i = values[k]
        k += 1
        zlb = particle_zmin[i]
        if zlb >= z_cap:
            break
        # every buffered hit nearer than anything still to come is final
        while count > 0 and buf_z[0] <= zlb and acc[3] > MIN_TRANSMITTANCE:
            acc = hit_layer(acc, buf_i[0], buf_z[0], d, cos_f, edge[1], x, radius, particle_rgba, cam, look)
            for m in range(BUFFER_SIZE - 1):
                buf_z[m] = buf_z[m + 1]
                buf_i[m] = buf_i[m + 1]
            count -= 1
        if acc[3] <= MIN_TRANSMITTANCE:
            break
        # ray-sphere: distance from the centre to the ray, computed directly (no cancellation for small spheres)
        rel = x[i] - cam.eye
        b = wp.dot(rel, d)
        perp = rel - d * b
        r = radius[i]
        disc = r * r - wp.dot(perp, perp)
        if disc < 0.0 or b <= 0.0:
            continue
        zh = (b - wp.sqrt(disc)) * cos_f
        if zh >= z_cap or zh <= cam.near:
            continue
        if zh < near_z:
            near_z = zh
            near_id = i
        if count == BUFFER_SIZE:  # full: the nearest is as good as final
            acc = hit_layer(acc, buf_i[0], buf_z[0], d, cos_f, edge[1], x, radius, particle_rgba, cam, look)
            for m in range(BUFFER_SIZE - 1):
                buf_z[m] = buf_z[m + 1]
                buf_i[m] = buf_i[m + 1]
            count -= 1
        j = count
        while j > 0 and buf_z[j - 1] > zh:
            buf_z[j] = buf_z[j - 1]
            buf_i[j] = buf_i[j - 1]
            j -= 1
        buf_z[j] = zh
        buf_i[j] = i
        count += 1
    for m in range(BUFFER_SIZE):
        if m < count and acc[3] > MIN_TRANSMITTANCE:
            acc = hit_layer(acc, buf_i[m], buf_z[m], d, cos_f, edge[1], x, radius, particle_rgba, cam, look)
    rgb = wp.vec3(acc[0], acc[1], acc[2]) + wp.vec3(bg[0], bg[1], bg[2]) * acc[3]
    image[py, px, 0] = wp.uint8(int(srgb(rgb[0]) * 255.0 + 0.5))
    image[py, px, 1] = wp.uint8(int(srgb(rgb[1]) * 255.0 + 0.5))
    image[py, px, 2] = wp.uint8(int(srgb(rgb[2]) * 255.0 + 0.5))
    depth[py, px] = wp.min(near_z, z_cap)
    first_id[py, px] = near_id
