"""Scene files and overrides are validated on load; every error names the file and the key."""

import textwrap

import pytest

import pbf_warp as pbf
from pbf_warp.scene import parse_override_value

GOOD = textwrap.dedent(
    """
    name = "mini"
    description = "a small tank"
    [simulation]
    fps = 30
    frames = 4
    substeps = 2
    iterations = 3
    gravity = [0.0, -9.81, 0.0]
    [domain]
    lower = [0.0, 0.0, 0.0]
    upper = [0.2, 0.2, 0.1]
    [particles]
    radius = 0.01
    [[fluid]]
    material = "water"
    lower = [0.0, 0.0, 0.0]
    upper = [0.1, 0.1, 0.1]
    [[colliders]]
    shape = "sphere"
    center = [0.15, 0.05, 0.05]
    radius = 0.03
    """
)


def write(tmp_path, text, name="mini.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bundled_scenes_load():
    names = pbf.bundled_scenes()
    assert {"dam_break", "double_dam_break", "drop", "dam_break_obstacle"} <= set(names)
    for name in names:
        scene = pbf.load_scene(name)
        assert scene.name == name and scene.description


def test_dam_break_geometry_is_martin_moyce():
    s = pbf.load_scene("dam_break")
    a = 0.146
    (f,) = s.fluids
    assert f.upper[0] - f.lower[0] == pytest.approx(a)
    assert f.upper[1] - f.lower[1] == pytest.approx(2 * a)
    assert s.domain.upper[0] - s.domain.lower[0] == pytest.approx(4 * a)


def test_spheric_geometry():
    s = pbf.load_scene("dam_break_obstacle")
    assert s.domain.upper == pytest.approx((3.22, 1.0, 1.0))
    (f,) = s.fluids
    assert (f.lower[0], f.upper[0], f.upper[1]) == pytest.approx((1.992, 3.22, 0.55))
    (c,) = s.colliders
    assert (c.lower[0], c.upper[0], c.upper[1]) == pytest.approx((0.6635, 0.8245, 0.161))
    assert (c.lower[2] - 0.5, c.upper[2] - 0.5) == pytest.approx((-0.2015, 0.2015))


def test_good_file_and_overrides(tmp_path):
    p = write(tmp_path, GOOD)
    s = pbf.load_scene(p)
    assert s.simulation.iterations == 3 and s.particles.h == pytest.approx(0.04)
    s = pbf.load_scene(p, overrides={"simulation.iterations": 6, "fluid.0.velocity": [1.0, 0.0, 0.0]})
    assert s.simulation.iterations == 6 and s.fluids[0].velocity == (1.0, 0.0, 0.0)
    s = pbf.load_scene(str(p), overrides={"fluid[0].velocity": [0.0, 2, 0.0]})
    assert s.fluids[0].velocity == (0.0, 2.0, 0.0)


BAD = [
    # (replace this, with this, the key the message must name)
    ("iterations = 3", "iterations = 3\nsubstepz = 2", "simulation.substepz"),
    ("iterations = 3", "iterations = 0", "simulation.iterations"),
    ("iterations = 3", "iterations = 2.5", "simulation.iterations"),
    ("iterations = 3", 'iterations = "3"', "simulation.iterations"),
    ("iterations = 3", "iterations = true", "simulation.iterations"),
    ("radius = 0.01", "radius = -0.01", "particles.radius"),
    ("radius = 0.01", "radius = 0.0", "particles.radius"),
    ("upper = [0.2, 0.2, 0.1]", "upper = [0.2, -0.2, 0.1]", "domain"),
    ("upper = [0.2, 0.2, 0.1]", "upper = [0.2, 0.2]", "domain.upper"),
    ('material = "water"', 'material = "lava"', "fluid[0].material"),
    ('material = "water"', 'material = "boba"', "fluid[0].material"),
    ("upper = [0.1, 0.1, 0.1]", "upper = [0.1, 0.5, 0.1]", "fluid[0]"),
    ("upper = [0.1, 0.1, 0.1]", "upper = [0.1, 0.1, 0.005]", "fluid[0]"),
    ("upper = [0.1, 0.1, 0.1]", "upper = [0.0, 0.1, 0.1]", "fluid[0]"),
    ('shape = "sphere"', 'shape = "cone"', "colliders[0].shape"),
    ("radius = 0.03", "radius = -0.03", "colliders[0].radius"),
    ("fps = 30", "fps = 30\nfps = 40", "line"),
    ('name = "mini"', "name = mini", "line"),
    ("gravity = [0.0, -9.81, 0.0]", 'gravity = [0.0, "down", 0.0]', "simulation.gravity"),
]


@pytest.mark.parametrize("old,new,key", BAD)
def test_bad_scene_names_file_and_key(tmp_path, old, new, key):
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1), "broken.toml")
    with pytest.raises(pbf.SceneError) as e:
        pbf.load_scene(p)
    msg = str(e.value)
    assert "broken.toml" in msg and key in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "overrides,key",
    [
        ({"simulation.iteratons": 2}, "simulation.iteratons"),
        ({"simulation.iterations": -1}, "simulation.iterations"),
        ({"particles.radius": "big"}, "particles.radius"),
        ({"fluid.3.lower": [0, 0, 0]}, "fluid.3"),
        ({"simulaton.fps": 2}, "simulaton"),
    ],
)
def test_bad_overrides(tmp_path, overrides, key):
    p = write(tmp_path, GOOD)
    with pytest.raises(pbf.SceneError) as e:
        pbf.load_scene(p, overrides=overrides)
    assert "mini.toml" in str(e.value) and key in str(e.value)


def test_unknown_scene_and_missing_file(tmp_path):
    with pytest.raises(pbf.SceneError, match="nonexistent_scene"):
        pbf.load_scene("nonexistent_scene")
    with pytest.raises(pbf.SceneError, match="missing.toml"):
        pbf.load_scene(tmp_path / "missing.toml")


def test_unknown_key_suggests_the_right_one(tmp_path):
    p = write(tmp_path, GOOD.replace("iterations = 3", "iteration = 3"))
    with pytest.raises(pbf.SceneError, match="did you mean 'simulation.iterations'"):
        pbf.load_scene(p)


def test_material_redefinition(tmp_path):
    p = write(tmp_path, GOOD + '\n[materials.water]\ndensity = 998.0\n[materials.syrup]\ndensity = 1300.0\nviscosity = 0.3\n')
    s = pbf.load_scene(p)
    assert s.materials["water"].density == 998.0 and s.materials["syrup"].viscosity == 0.3
    bad = write(tmp_path, GOOD + "\n[materials.water]\ndensty = 998.0\n", "b.toml")
    with pytest.raises(pbf.SceneError, match="materials.water.densty"):
        pbf.load_scene(bad)


def test_override_values_parse_as_toml():
    assert parse_override_value("6") == 6
    assert parse_override_value("0.5") == 0.5
    assert parse_override_value("[0, -1, 0]") == [0, -1, 0]
    assert parse_override_value("water") == "water"


def test_surface_tension_gives_the_cohesion(tmp_path):
    from pbf_warp.materials import SURFACE_TENSION_PER_COHESION, material_cohesion

    s = pbf.load_scene(write(tmp_path, GOOD + "\n[materials.water]\nsurface_tension = 0.072\n"))
    water, oil = s.materials["water"], s.materials["oil"]
    assert water.surface_tension == 0.072 and water.cohesion == 0.0
    h = 0.04
    # sigma = (21 / 7040) rho0 kappa h^2 (materials.py), both ways
    assert material_cohesion(water, h) == pytest.approx(0.072 / (21.0 / 7040.0 * 1000.0 * h * h))
    assert SURFACE_TENSION_PER_COHESION * oil.density * material_cohesion(oil, h) * h * h == pytest.approx(0.03)
    # a cohesion given replaces the built-in's surface tension, and the two together are an error
    s = pbf.load_scene(write(tmp_path, GOOD + "\n[materials.oil]\ncohesion = 5.0\n", "c.toml"))
    assert s.materials["oil"].surface_tension is None and material_cohesion(s.materials["oil"], h) == 5.0
    both = write(tmp_path, GOOD + "\n[materials.oil]\ncohesion = 5.0\nsurface_tension = 0.03\n", "d.toml")
    with pytest.raises(pbf.SceneError, match="materials.oil.surface_tension"):
        pbf.load_scene(both)
