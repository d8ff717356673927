"""`pbf-warp render` and `run --preview`: the right frames, the video's frame count and size, stages read through
the composed USD API (value clips too), colliders drawn by both, per-material colour schemes and opacity, and bad
input as one line with exit code 2."""

import subprocess
import sys

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

import pbf_warp as pbf
from pbf_warp.cli import main
from pbf_warp.render import Camera, Renderer, RenderSettings, Solid
from pbf_warp.render_io import StageReader

SMALL = ["--set", "particles.radius=0.012"]  # dam_break with ~400 particles
LOOK = ["--resolution", "96x64", "--quiet"]


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    path = tmp_path_factory.mktemp("stage") / "dam.usd"
    assert main(["run", "dam_break", "--frames", "3", "--out", str(path), "--quiet", *SMALL]) == 0
    return path


def iter_frames(im):
    for k in range(im.n_frames):
        im.seek(k)
        yield k


def frames_in(folder):
    return sorted(p.name for p in folder.glob("frame_*.png"))


def test_render_writes_a_png_per_frame_and_a_video_of_as_many(stage, tmp_path):
    out, video = tmp_path / "frames", tmp_path / "dam.mp4"
    assert main(["render", str(stage), "--out", str(out), "--video", str(video), *LOOK]) == 0
    assert frames_in(out) == [f"frame_{k:04d}.png" for k in range(4)]
    assert iio.imread(out / "frame_0002.png").shape == (64, 96, 3)
    count, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert count == 4
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert tuple(meta["size"]) == (96, 64)
    reader.close()


def test_render_frame_selection_and_gif(stage, tmp_path):
    out, gif = tmp_path / "frames", tmp_path / "dam.gif"
    assert main(["render", str(stage), "--out", str(out), "--frames", "0:4:3", "--video", str(gif), "--color",
                 "velocity", *LOOK]) == 0
    assert frames_in(out) == ["frame_0000.png", "frame_0003.png"]
    with Image.open(gif) as im:  # frame 0 at rest and frame 3 falling differ in colour, so GIF keeps both
        assert im.n_frames == 2 and im.size == (96, 64)
        # every third frame of 60 fps plays in real time at 20 fps: 50 ms a frame
        assert [im.info["duration"] for _ in iter_frames(im)] == [50, 50]


def test_run_preview_renders_every_frame_while_simulating(tmp_path):
    usd = tmp_path / "dam.usd"
    assert main(["run", "dam_break", "--frames", "2", "--out", str(usd), "--preview", *SMALL, *LOOK,
                 "--shading", "diffuse", "--color", "velocity"]) == 0
    assert frames_in(tmp_path / "dam_preview") == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    assert usd.is_file()
    # the fluid is in the picture: the column's blue, not only floor and sky
    img = iio.imread(tmp_path / "dam_preview" / "frame_0000.png").astype(int)
    assert np.sum((img[..., 2] > img[..., 0] + 60)) > 100


def _clip_stage(folder):
    """A stage in the layout of per-frame layers joined by value clips, with displayColor and a container."""
    frames = []
    for k in range(2):
        layer = Usd.Stage.CreateNew(str(folder / f"clip.{k}.usda"))
        pts = UsdGeom.Points.Define(layer, "/World/Fluid")
        x = np.array([[0.5 + 0.1 * k, 0.3, 0.5], [0.3, 0.3, 0.5]], np.float32)
        pts.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(x), float(k))
        layer.GetRootLayer().Save()
        frames.append(f"./clip.{k}.usda")
    top = Usd.Stage.CreateNew(str(folder / "clips.usda"))
    UsdGeom.SetStageUpAxis(top, UsdGeom.Tokens.y)
    top.SetStartTimeCode(0)
    top.SetEndTimeCode(1)
    world = UsdGeom.Xform.Define(top, "/World")
    top.SetDefaultPrim(world.GetPrim())
    pts = UsdGeom.Points.Define(top, "/World/Fluid")
    pts.CreateWidthsAttr(Vt.FloatArray([0.3]))
    pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(0.9, 0.1, 0.1)]))
    clips = Usd.ClipsAPI(pts.GetPrim())
    clips.SetClipAssetPaths(Sdf.AssetPathArray(frames))
    clips.SetClipPrimPath("/World/Fluid")
    clips.SetClipActive(Vt.Vec2dArray([Gf.Vec2d(0, 0), Gf.Vec2d(1, 1)]))
    clips.SetClipTimes(Vt.Vec2dArray([Gf.Vec2d(0, 0), Gf.Vec2d(1, 1)]))
    cube = UsdGeom.Cube.Define(top, "/World/Container")
    cube.CreateSizeAttr(1.0)
    cube.AddTranslateOp().Set(Gf.Vec3d(0.5, 0.5, 0.5))
    top.GetRootLayer().Save()
    return folder / "clips.usda"


def test_value_clip_stage_with_display_color_and_container(tmp_path):
    path = _clip_stage(tmp_path)
    reader = StageReader(path)
    assert reader.times() == [0.0, 1.0]
    assert np.allclose(reader.frame(1.0).positions[0], [0.6, 0.3, 0.5])
    lo, hi = reader.box()
    assert np.allclose(lo, 0.0) and np.allclose(hi, 1.0)
    out = tmp_path / "frames"
    assert main(["render", str(path), "--out", str(out), *LOOK]) == 0
    assert frames_in(out) == ["frame_0000.png", "frame_0001.png"]
    img = iio.imread(out / "frame_0001.png").astype(int)
    assert np.sum((img[..., 0] > 150) & (img[..., 1] < 80)) > 50  # the displayColor red


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "pbf_warp.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


BAD = [
    (["render", "missing.usd"], "missing.usd"),
    (["render", "STAGE", "--resolution", "big"], "--resolution"),
    (["render", "STAGE", "--resolution", "0x10"], "--resolution"),
    (["render", "STAGE", "--resolution", "95x64", "--video", "v.mp4"], "even"),
    (["render", "STAGE", "--video", "v.avi"], "--video"),
    (["render", "STAGE", "--fov", "0"], "--fov"),
    (["render", "STAGE", "--frames", "9:"], "--frames"),
    (["render", "STAGE", "--frames", "a:b"], "--frames"),
    (["render", "STAGE", "--camera", "/World/NoCam"], "/World/NoCam"),
    (["render", "STAGE", "--shading", "toon"], "--shading"),
    (["run", "dam_break", "--video", "v.mp4"], "--preview"),
    (["run", "dam_break", "--preview", "--speed-max", "-1"], "--speed-max"),
    (["render", "STAGE", "--color", "water=blue"], "--color"),
    (["render", "STAGE", "--color", "=velocity"], "--color"),
    (["render", "STAGE", "--opacity", "water=2"], "--opacity"),
    (["render", "STAGE", "--opacity", "water"], "--opacity"),
    (["render", "STAGE", "--opacity", "milk_tea=0.5"], "milk_tea"),  # not a material of this stage
    (["run", "dam_break", "--preview", "--color", "boba=velocity"], "boba"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[" ".join(a[1:]) for a, _ in BAD])
def test_bad_input_is_one_line_exit_2_and_no_output(args, needle, stage, tmp_path):
    args = [str(stage) if a == "STAGE" else a for a in args]
    r = run_cli(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())


def test_existing_frames_are_kept_without_force(stage, tmp_path):
    out = tmp_path / "frames"
    assert main(["render", str(stage), "--out", str(out), "--frames", "0", *LOOK]) == 0
    r = run_cli("render", str(stage), "--out", str(out), "--frames", "0", *LOOK, cwd=tmp_path)
    assert r.returncode == 2 and "--force" in r.stderr
    assert main(["render", str(stage), "--out", str(out), "--frames", "0", "--force", *LOOK]) == 0


def test_not_a_stage(tmp_path):
    p = tmp_path / "junk.usda"
    p.write_text("this is not usd\n")
    r = run_cli("render", str(p), "--out", str(tmp_path / "f"), cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "junk.usda" in r.stderr, r.stderr


COLLIDER_SCENE = """
name = "colliders"
[simulation]
fps = 60
frames = 2
[domain]
lower = [0.0, 0.0, 0.0]
upper = [0.4, 0.3, 0.3]
[particles]
radius = 0.012
[[fluid]]
material = "water"
lower = [0.0, 0.0, 0.0]
upper = [0.12, 0.12, 0.3]
[[colliders]]
shape = "sphere"
center = [0.28, 0.08, 0.2]
radius = 0.06
[[colliders]]
shape = "box"
lower = [0.2, 0.0, 0.02]
upper = [0.36, 0.1, 0.1]
"""


def test_colliders_drawn_by_render_as_by_the_preview(tmp_path):
    """The stage's /World/Colliders prims come back as the scene's colliders, and `render` draws them through the
    preview's code: the same frame from the stage and from the running simulation is the same image, and the
    collider's grey is where its centre projects."""
    scene_file = tmp_path / "colliders.toml"
    scene_file.write_text(COLLIDER_SCENE)
    usd = tmp_path / "c.usd"
    assert main(["run", str(scene_file), "--out", str(usd), "--preview", str(tmp_path / "preview"), *LOOK]) == 0
    reader = StageReader(usd)
    scene = pbf.load_scene(str(scene_file))
    solids = sorted(reader.solids(), key=lambda s: s.shape)
    expected = sorted((Solid.of(c) for c in scene.colliders), key=lambda s: s.shape)
    assert [s.shape for s in solids] == [s.shape for s in expected] == ["box", "sphere"]
    for a, b in zip(solids, expected):
        assert np.allclose(a.corners(), b.corners(), atol=1e-6), (a, b)
    out = tmp_path / "render"
    assert main(["render", str(usd), "--out", str(out), *LOOK]) == 0
    for name in ("frame_0000.png", "frame_0002.png"):
        a = iio.imread(out / name).astype(int)
        b = iio.imread(tmp_path / "preview" / name).astype(int)
        assert np.abs(a - b).max() <= 1, name
    # at the sphere collider's projected centre the nearest surface is the sphere's front
    lo, hi = reader.box()
    cam = Camera.framing(lo, hi, aspect=96 / 64)
    right, up, fwd = cam.axes()
    rel = np.array([0.28, 0.08, 0.2]) - np.array(cam.position)
    f = 0.5 * 64 / np.tan(np.radians(cam.fov) / 2)
    x, y = int(48 + f * (rel @ right) / (rel @ fwd)), int(32 - f * (rel @ up) / (rel @ fwd))
    renderer = Renderer(RenderSettings(width=96, height=64))
    renderer.render(reader.frame(0.0), cam, lo, hi, solids=solids)
    with_solids = renderer.depth()[y, x]
    renderer.render(reader.frame(0.0), cam, lo, hi)
    assert with_solids == pytest.approx(rel @ fwd - 0.06, abs=0.01) and renderer.depth()[y, x] > with_solids + 0.05


TWO_MATERIALS = """
name = "two"
[domain]
lower = [0.0, 0.0, 0.0]
upper = [0.4, 0.3, 0.3]
[particles]
radius = 0.012
[[fluid]]                    # in front, as the default camera sees it
material = "water"
lower = [0.0, 0.0, 0.16]
upper = [0.4, 0.15, 0.3]
[[fluid]]
material = "oil"
lower = [0.0, 0.0, 0.0]
upper = [0.4, 0.15, 0.14]
"""


def test_per_material_opacity_and_scheme_flags(tmp_path):
    """On a two-material stage, --opacity and --color NAME=velocity change the named material's pixels only."""
    scene_file = tmp_path / "two.toml"
    scene_file.write_text(TWO_MATERIALS)
    usd = tmp_path / "two.usd"
    assert main(["run", str(scene_file), "--frames", "1", "--out", str(usd), "--quiet"]) == 0
    reader = StageReader(usd)
    assert set(reader.material_names()) == {"water", "oil"}
    base, clear, fast = (tmp_path / k for k in ("base", "clear", "fast"))
    assert main(["render", str(usd), "--out", str(base), "--frames", "1", *LOOK]) == 0
    assert main(["render", str(usd), "--out", str(clear), "--frames", "1", "--opacity", "water=0", *LOOK]) == 0
    assert main(["render", str(usd), "--out", str(fast), "--frames", "1", "--color", "oil=velocity", *LOOK]) == 0
    a, b, c = (iio.imread(d / "frame_0001.png").astype(int) for d in (base, clear, fast))
    water_blue = (a[..., 2] > a[..., 0] + 60)
    oil_gold = (a[..., 0] > a[..., 2] + 60)
    assert water_blue.sum() > 100 and oil_gold.sum() > 20
    # water at opacity 0 is gone: no blue left, and the oil (the block inside the water) shows through it
    assert (b[..., 2] > b[..., 0] + 60).sum() < 0.05 * water_blue.sum()
    assert (b[..., 0] > b[..., 2] + 60).sum() > oil_gold.sum()
    # oil by speed: the gold turns into the scheme's blues, the water is untouched
    assert (c[..., 0] > c[..., 2] + 60).sum() < 0.05 * oil_gold.sum()
    assert np.array_equal(c[water_blue], a[water_blue])


def test_material_opacity_key_is_validated_and_used(tmp_path):
    """materials.NAME.opacity: in [0, 1], a SceneError naming the file and the key otherwise (exit 2 from run);
    a valid one is the material's opacity."""
    good = tmp_path / "good.toml"
    good.write_text(COLLIDER_SCENE + "[materials.water]\nopacity = 0.4\n")
    assert pbf.load_scene(str(good)).materials["water"].opacity == pytest.approx(0.4)
    assert pbf.load_scene("boba_tea").materials["boba"].opacity == 1.0
    for value in ("1.5", "-0.1", '"half"'):
        bad = tmp_path / "bad.toml"
        bad.write_text(COLLIDER_SCENE + f"[materials.water]\nopacity = {value}\n")
        with pytest.raises(pbf.SceneError) as e:
            pbf.load_scene(str(bad))
        assert "bad.toml" in str(e.value) and "materials.water.opacity" in str(e.value)
    r = run_cli("run", str(bad), "--frames", "1", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "materials.water.opacity" in r.stderr
