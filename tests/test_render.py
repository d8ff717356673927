"""The renderer's geometry against analytic references (no golden images): silhouettes, highlights, occlusion,
order of translucent layers, the velocity scheme, solid colliders, and the per-material look (colour scheme and
opacity per material) as compositing facts."""

import math
from dataclasses import replace

import numpy as np
import pytest

from helpers import CUDA
from pbf_warp.materials import builtin_material
from pbf_warp.preview import material_look, stage_look
from pbf_warp.render import Camera, Particles, Renderer, RenderSettings, Solid

BARE = dict(floor=False, shadow=False, container=False)
LOWER, UPPER = (-1.0, -1.0, -3.0), (1.0, 1.0, 0.0)  # a box around the test spheres (depth range of the sort key)
CAMERA = Camera(position=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), fov=40.0)
DEVICES = ["cpu"] + (["cuda"] if CUDA else [])


def render(centers, radii, *, colors=None, opacities=None, velocities=None, particle_speed_max=None, solids=(),
           device="cpu", **settings):
    s = RenderSettings(**{"width": 320, "height": 240, "shading": "flat", **BARE, **settings})
    r = Renderer(s, device=device)
    p = Particles(np.asarray(centers, np.float32), np.asarray(radii, np.float32), colors=colors, opacities=opacities,
                  velocities=velocities, speed_max=particle_speed_max)
    image = r.render(p, CAMERA, LOWER, UPPER, solids=solids)
    return r, image


def focal_px(height=240, fov=40.0):
    return 0.5 * height / math.tan(math.radians(fov) / 2.0)


def to_pixel(p, width=320, height=240):
    """Pixel coordinates (x right, y down) of a camera-space point of CAMERA (which looks down -z)."""
    f = focal_px(height)
    return 0.5 * width + f * p[0] / -p[2], 0.5 * height - f * p[1] / -p[2]


@pytest.mark.parametrize("device", DEVICES)
def test_silhouette_radius_on_axis_within_one_pixel(device):
    d, r = 2.0, 0.25
    renderer, _ = render([[0.0, 0.0, -d]], [r], device=device)
    mask = renderer.first_id() == 0
    expected = focal_px() * math.tan(math.asin(r / d))  # the cone of rays touching the sphere
    measured = math.sqrt(mask.sum() / math.pi)
    assert abs(measured - expected) < 1.0, (measured, expected)
    # centred where the centre projects
    ys, xs = np.nonzero(mask)
    assert abs(xs.mean() + 0.5 - 160.0) < 0.5 and abs(ys.mean() + 0.5 - 120.0) < 0.5
    # and the depth buffer holds the nearest point of the sphere
    assert renderer.depth()[120, 160] == pytest.approx(d - r, abs=1e-3)


def test_silhouette_off_axis_matches_tangent_planes():
    """Far off axis a sphere projects to an ellipse stretched outwards; its extent along the image row through the
    centre is where the planes through the camera's vertical axis touch the sphere."""
    c, r = np.array([0.55, 0.0, -1.6]), 0.2
    renderer, _ = render([c], [r])
    row = renderer.first_id()[120] == 0
    xs = np.nonzero(row)[0]
    theta, delta = math.atan2(c[0], -c[2]), math.asin(r / math.hypot(c[0], c[2]))
    lo, hi = (160.0 + focal_px() * math.tan(theta + s * delta) for s in (-1, 1))
    assert abs(xs.min() - lo) <= 1.0 and abs(xs.max() + 1 - hi) <= 1.0, (xs.min(), xs.max() + 1, lo, hi)
    width_on_axis = 2 * focal_px() * math.tan(math.asin(r / np.linalg.norm(c)))
    assert xs.size > width_on_axis + 2  # the stretch is real, not within the tolerance


def test_specular_highlight_where_light_and_view_put_it():
    c, r = np.array([0.15, -0.05, -2.0]), 0.5
    light = np.array([-0.5, 0.8, 0.6])
    light /= np.linalg.norm(light)
    look = dict(light=tuple(light), shininess=400.0, specular=0.6, width=320, height=240)
    dark = [(0.05, 0.05, 0.05)]
    _, phong = render([c], [r], colors=dark, shading="phong", **look)
    _, diffuse = render([c], [r], colors=dark, shading="diffuse", **look)
    spec = phong.astype(float).sum(2) - diffuse.astype(float).sum(2)
    ys, xs = np.nonzero(spec >= 0.9 * spec.max())
    measured = xs.mean() + 0.5, ys.mean() + 0.5
    # the point whose normal is the half vector of the light and of the direction to the eye there
    n = light + (-c) / np.linalg.norm(c)
    for _ in range(50):
        n /= np.linalg.norm(n)
        p = c + r * n
        n = light - p / np.linalg.norm(p)
    expected = to_pixel(c + r * n / np.linalg.norm(n))
    assert math.dist(measured, expected) < 1.0, (measured, expected)
    assert spec.max() > 100  # a real highlight
    # flat shading has none: one colour inside the silhouette
    renderer, flat = render([c], [r], colors=dark, shading="flat", **look)
    assert len(np.unique(flat[renderer.first_id() == 0].reshape(-1, 3), axis=0)) == 1


@pytest.mark.parametrize("device", DEVICES)
def test_near_sphere_hides_far_sphere_in_any_order(device):
    near, far = [0.0, 0.0, -1.5], [0.2, 0.1, -2.2]
    red, green = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    a, img_a = render([near, far], [0.2, 0.3], colors=[red, green], device=device)
    b, img_b = render([far, near], [0.3, 0.2], colors=[green, red], device=device)
    ids_a, ids_b = a.first_id(), b.first_id()
    assert np.array_equal(img_a, img_b)
    near_mask = ids_a == 0
    assert np.array_equal(near_mask, ids_b == 1)
    # the far sphere shows only around the near one, and the near disc is the same as when it is alone
    alone, _ = render([near], [0.2], device=device)
    assert np.array_equal(alone.first_id() == 0, near_mask)
    far_mask = ids_a == 1
    assert far_mask.sum() > 1000
    # where both cover a pixel, the near one's colour and depth win
    both = near_mask & (render([far], [0.3], device=device)[0].first_id() == 0)
    assert both.sum() > 1000
    px = img_a[both]
    assert np.all(px[:, 0] == 255) and np.all(px[:, 1] == 0)
    assert np.all(a.depth()[both] < 1.5)


def test_intersecting_spheres_show_the_nearer_surface_per_pixel():
    """Two spheres cut into each other: per pixel the nearer surface wins, whichever centre is nearer."""
    c1, c2 = np.array([-0.1, 0.0, -2.0]), np.array([0.1, 0.0, -2.05])
    renderer, _ = render([c1, c2], [0.3, 0.3])
    ids, depth = renderer.first_id(), renderer.depth()
    f = focal_px()
    for x in range(100, 220, 3):
        d = np.array([(x + 0.5 - 160) / f, (120 - 120.5) / f, -1.0])
        d /= np.linalg.norm(d)
        hits = []
        for k, c in enumerate((c1, c2)):
            b = d @ c
            disc = 0.09 - np.sum((c - b * d) ** 2)
            if disc >= 0:
                hits.append(((b - math.sqrt(disc)) * -d[2], k))
        if hits:
            z, k = min(hits)
            assert ids[120, x] == k and depth[120, x] == pytest.approx(z, abs=1e-4)


def srgb_to_linear(v):
    v = np.asarray(v, float) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def test_translucent_layers_composite_front_to_back():
    near, far = [0.0, 0.0, -1.5], [0.0, 0.0, -2.5]
    red, green = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    _, sky = render([[0.0, 0.0, 5.0]], [0.1])  # behind the camera: sky only
    _, img = render([near, far], [0.2, 0.4], colors=[red, green], opacities=[0.5, 0.5])
    _, swapped = render([far, near], [0.4, 0.2], colors=[green, red], opacities=[0.5, 0.5])
    assert np.array_equal(img, swapped)
    bg = srgb_to_linear(sky[120, 160])
    expected = 0.5 * np.array(red) + 0.25 * np.array(green) + 0.25 * bg
    assert np.allclose(srgb_to_linear(img[120, 160]), expected, atol=0.01)


def test_velocity_scheme_makes_fast_particles_lighter_and_more_transparent():
    speeds = [0.0, 0.5, 1.0, 3.0]
    centers = [[-0.6 + 0.4 * k, 0.0, -2.5] for k in range(4)]
    v = [[s, 0.0, 0.0] for s in speeds]
    renderer, _ = render(centers, [0.15] * 4, velocities=v, color="velocity", speed_max=1.0, alpha_min=0.25)
    rgba = renderer.rgba.numpy()
    assert rgba[0, 3] == pytest.approx(1.0) and rgba[2, 3] == pytest.approx(0.25) and rgba[3, 3] == pytest.approx(0.25)
    assert rgba[0, 3] > rgba[1, 3] > rgba[2, 3]
    lightness = rgba[:, :3].sum(1)
    assert lightness[0] < lightness[1] < lightness[2]


def test_pair_buffer_grows_and_the_frame_is_redone():
    """Spheres that cover far more tiles than the first guess (4 per particle): the frame is rendered again with
    room, and every sphere is there."""
    centers = [[-0.3 + 0.6 * (k % 2), -0.2 + 0.4 * (k // 2), -1.0 - 0.1 * k] for k in range(4)]
    renderer, _ = render(centers, [0.3] * 4, tile_size=4)
    assert renderer.pairs_needed > 1024 and renderer.capacity >= renderer.pairs_needed
    ids = renderer.first_id()
    assert set(np.unique(ids)) == {-1, 0, 1, 2, 3}


def test_floor_shadow_falls_along_the_light():
    light = np.array([1.0, 1.0, 0.0])
    c, r = np.array([0.0, 0.4, -2.0]), 0.15
    cam = Camera((0.0, 1.5, 0.5), (0.0, 0.0, -2.0))
    s = RenderSettings(width=320, height=240, light=tuple(light), container=False)
    lit, shaded = Renderer(replace(s, shadow=False)), Renderer(s)
    p = Particles(np.array([c], np.float32), np.array([r], np.float32))
    box = ((-1.0, 0.0, -3.0), (1.0, 1.0, -1.0))
    dark = lit.render(p, cam, *box).astype(float).sum(2) - shaded.render(p, cam, *box).astype(float).sum(2)
    ys, xs = np.nonzero(dark > 0.5 * dark.max())
    # the shadow's centre: the sphere's centre carried down to the floor against the light
    q = c - light / light[1] * c[1]
    right, up, fwd = cam.axes()
    rel = q - np.array(cam.position)
    f = focal_px()
    expected = 160 + f * (rel @ right) / (rel @ fwd), 120 - f * (rel @ up) / (rel @ fwd)
    assert math.dist((xs.mean() + 0.5, ys.mean() + 0.5), expected) < 3.0


@pytest.mark.parametrize("device", DEVICES)
def test_sphere_collider_hides_the_particle_behind_it_with_its_projected_silhouette(device):
    """A solid sphere between the camera and a particle: the particle's disc loses exactly the collider's projected
    disc (radius f tan(asin(R / d)) to within 1 px), where the depth is the collider's nearest point; a particle
    in front of the collider is drawn over it."""
    ball = Solid("sphere", center=(0.0, 0.0, -2.0), radius=0.2)
    far = [[0.0, 0.0, -3.0]]
    alone, _ = render(far, [0.5], device=device)
    hidden, img = render(far, [0.5], solids=[ball], device=device)
    covered = (alone.first_id() == 0) & (hidden.first_id() == -1)
    expected = focal_px() * math.tan(math.asin(0.2 / 2.0))
    assert abs(math.sqrt(covered.sum() / math.pi) - expected) < 1.0, (math.sqrt(covered.sum() / math.pi), expected)
    ys, xs = np.nonzero(covered)
    assert abs(xs.mean() + 0.5 - 160.0) < 0.5 and abs(ys.mean() + 0.5 - 120.0) < 0.5
    assert hidden.depth()[120, 160] == pytest.approx(1.8, abs=1e-3)
    assert np.array_equal(hidden.first_id() == 0, (alone.first_id() == 0) & ~covered)  # the rest is still seen
    # opaque grey where the collider is, not the particle's blue
    px = img[covered].astype(int)
    assert np.all(np.abs(px[:, 0] - px[:, 2]) < 20)
    # in front of the collider, the particle wins
    front, _ = render([[0.0, 0.0, -1.0]], [0.05], solids=[ball], device=device)
    assert front.first_id()[120, 160] == 0 and front.depth()[120, 160] == pytest.approx(0.95, abs=1e-3)


def test_box_collider_silhouette_is_its_projected_corners_and_it_occludes():
    """A solid box seen from off its axis: the pixels it covers span the projected corners' extent (within 1 px),
    the front face is at its depth, and a particle behind the box is hidden where the box covers it."""
    lower, upper = (-0.35, -0.3, -2.6), (0.05, 0.2, -2.0)
    box = Solid("box", lower=lower, upper=upper)
    r, _ = render([[-0.15, -0.05, -3.2]], [0.3], solids=[box], shading="diffuse")
    solid = (r.first_id() == -1) & (r.depth() < 1e29)
    corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1]) for z in (lower[2], upper[2])])
    px = np.array([to_pixel(c) for c in corners])
    ys, xs = np.nonzero(solid)
    assert abs(xs.min() - px[:, 0].min()) <= 1.0 and abs(xs.max() + 1 - px[:, 0].max()) <= 1.0, (xs.min(), xs.max(), px)
    assert abs(ys.min() - px[:, 1].min()) <= 1.0 and abs(ys.max() + 1 - px[:, 1].max()) <= 1.0, (ys.min(), ys.max(), px)
    cx, cy = (int(v) for v in to_pixel((-0.15, -0.05, -2.0)))
    assert r.depth()[cy, cx] == pytest.approx(2.0, abs=1e-4)
    # the particle behind shows only outside the box's silhouette
    alone, _ = render([[-0.15, -0.05, -3.2]], [0.3])
    seen = alone.first_id() == 0
    assert np.array_equal(r.first_id() == 0, seen & ~solid) and (seen & solid).sum() > 1000


def test_per_particle_velocity_scheme_in_material_mode():
    """speed_max > 0 colours that particle by speed (and scales its opacity), the others keep their own colour."""
    red = (1.0, 0.0, 0.0)
    centers = [[-0.4, 0.0, -2.5], [0.0, 0.0, -2.5], [0.4, 0.0, -2.5]]
    v = [[2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    renderer, _ = render(centers, [0.15] * 3, colors=[red] * 3, opacities=[0.8] * 3, velocities=v,
                         particle_speed_max=[0.0, 4.0, 1.0], alpha_min=0.25)
    rgba = renderer.rgba.numpy()
    assert np.allclose(rgba[0], [1.0, 0.0, 0.0, 0.8])  # its own colour, though fast
    assert rgba[1, 3] == pytest.approx(0.8 * (1.0 - 0.75 * 0.5))  # half speed: the scheme's opacity times its own
    assert rgba[1, 2] > rgba[1, 0]  # a blue of the scheme
    assert rgba[2, 3] == pytest.approx(0.8) and rgba[2, 2] > rgba[2, 0]  # at rest: the slow end, its opacity


def test_translucent_material_shows_the_opaque_pearl_inside_it():
    """A milk tea drawn at opacity 0.3 (material_look with a per-material flag) over an opaque boba pearl inside
    it: front to back, 0.3 tea + 0.7 pearl where both are, and 0.3 tea + 0.7 sky where the tea alone is."""
    tea, boba = builtin_material("milk_tea"), builtin_material("boba")
    settings = RenderSettings(material_opacity=(("milk_tea", 0.3),), material_schemes=(("boba", "material"),))
    colors, alpha, smax = material_look(settings, [tea, boba], 1.0)
    assert alpha.tolist() == pytest.approx([0.3, 1.0]) and smax.tolist() == [0.0, 0.0]
    centers = [[0.0, 0.0, -2.5], [0.0, 0.0, -2.5]]  # the pearl at the tea's centre
    r, img = render(centers, [0.6, 0.2], colors=colors, opacities=alpha)
    _, sky = render([[0.0, 0.0, 5.0]], [0.1])
    lin = srgb_to_linear(img)
    both = np.array(tea.color) * 0.3 + np.array(boba.color) * 0.7
    assert np.allclose(lin[120, 160], both, atol=0.01)
    x = 160 + int(0.8 * focal_px() * math.tan(math.asin(0.6 / 2.5)))  # inside the tea, outside the pearl
    assert np.allclose(lin[120, x], 0.3 * np.array(tea.color) + 0.7 * srgb_to_linear(sky[120, x]), atol=0.01)
    # opaque, the tea hides the pearl entirely
    r, img = render(centers, [0.6, 0.2], colors=colors, opacities=[1.0, 1.0])
    assert np.allclose(srgb_to_linear(img[120, 160]), tea.color, atol=0.01)
    # the materials' own schemes and opacities without flags: boba by speed, both opaque
    colors, alpha, smax = material_look(RenderSettings(), [tea, boba], 1.5)
    assert alpha.tolist() == [1.0, 1.0] and smax.tolist() == [0.0, 1.5]


def test_stage_look_changes_only_the_materials_it_names():
    """On a stage's particles: --opacity NAME=A sets that material's opacity only, --color NAME=velocity makes only
    that material's speed_max positive (over opacity A or 1), everything else keeps the stage's values."""
    ids = np.array([0, 0, 1, 1, 2], np.int32)
    p = Particles(np.zeros((5, 3), np.float32), np.full(5, 0.01, np.float32), colors=np.full((5, 3), 0.5, np.float32),
                  opacities=np.array([1.0, 1.0, 0.4, 0.4, 0.9], np.float32), velocities=np.zeros((5, 3), np.float32),
                  material_ids=ids, material_names=("milk_tea", "boba", "water"))
    s = RenderSettings(material_opacity=(("milk_tea", 0.25),), material_schemes=(("boba", "velocity"),))
    q = stage_look(p, s, 2.0)
    assert q.opacities.tolist() == pytest.approx([0.25, 0.25, 1.0, 1.0, 0.9])
    assert q.speed_max.tolist() == [0.0, 0.0, 2.0, 2.0, 0.0]
    assert stage_look(p, RenderSettings(), 2.0) is p


def test_one_value_for_all_is_copied_once_and_changes_are_seen():
    """A radius given as one number stays on the device between frames; a new number, or per-particle values,
    replace it."""
    r = Renderer(RenderSettings(width=320, height=240, shading="flat", **BARE))
    x = np.array([[0.0, 0.0, -2.0]], np.float32)
    sizes = []
    for radius in (0.2, 0.2, 0.3, np.array([0.1], np.float32), 0.3):
        r.render(Particles(x, radius), CAMERA, LOWER, UPPER)
        sizes.append(int((r.first_id() == 0).sum()))
    assert sizes[0] == sizes[1] < sizes[2] == sizes[4] and sizes[3] < sizes[0]
