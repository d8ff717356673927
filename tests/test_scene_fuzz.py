"""Fuzzing the scene loader: a mutated scene file either loads or raises SceneError, never anything else.

Hypothesis mutates the bundled scenes four ways: keys (renamed, dropped, added, nested), types (a value replaced
by one of another TOML type), values (extremes: 0, negatives, huge integers, inf, nan, empty lists, long
strings) and syntax (characters of the file text inserted, deleted or replaced). Derandomised, so CI sees the
same cases every run; PBF_WARP_FUZZ_RANDOM=1 explores new ones.
"""

import copy
import os
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pbf_warp as pbf
from pbf_warp.scene import SceneError, bundled_scenes

EXAMPLES = 600
SCENES = {name: path.read_text() for name, path in sorted(bundled_scenes().items())}

FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, print_blob=True,
                derandomize=not os.environ.get("PBF_WARP_FUZZ_RANDOM"),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _toml_value(v) -> str:
    """A Python value as TOML text (what tomllib reads back), nan and inf included."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + "".join(_toml_char(c) for c in v) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_value(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _toml_char(c: str) -> str:
    """One character of a TOML basic string, escaped unless printable (a lone surrogate cannot be written)."""
    if c.isprintable() and c not in '"\\':
        return c
    if 0xD800 <= ord(c) < 0xE000:
        return "?"
    return f"\\u{ord(c):04x}" if ord(c) < 0x10000 else f"\\U{ord(c):08x}"


def _dump(table: dict) -> str:
    """A table as TOML text, every value inline (enough for any nesting)."""
    return "\n".join(f"{_toml_value(k)} = {_toml_value(v)}" for k, v in table.items()) + "\n"


scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.integers(),  # tomllib reads integers of any size
    st.sampled_from([0, -1, 1, 2**31, 2**63 - 1, -(2**63), 10**18, 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, 5e-324, 1e-12, 1e38, 3.5e38, float("inf"), float("nan")]),
    st.text(max_size=12),
    st.sampled_from(["box", "sphere", "water", "oil", "styrofoam", "fluid", "rigid", ""]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=3)),
                      max_leaves=8)
extremes = st.sampled_from([0, -1, 2**63 - 1, 10**400, -(10**400), 0.0, -0.0, 5e-324, 1e-300, 1e300, 3.5e38,
                            float("inf"), float("-inf"), float("nan"), True, "", [], {}])
key_names = st.one_of(st.text(max_size=10), st.sampled_from(
    ["simulation", "domain", "particles", "fluid", "colliders", "materials", "rigid", "name", "description",
     "fps", "substeps", "iterations", "radius", "lower", "upper", "center", "shape", "material", "velocity",
     "cfl", "max_speed", "max_substeps", "max_depth_number", "smoothing_radius", "friction", "restitution",
     "density", "kind"]))


def _paths(node, prefix=()):
    """Every (path, value) in a parsed table, lists included."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _parent(root, path):
    node = root
    for p in path[:-1]:
        node = node[p]
    return node


@st.composite
def mutated_tables(draw):
    raw = tomllib.loads(SCENES[draw(st.sampled_from(sorted(SCENES)))])
    for _ in range(draw(st.integers(1, 4))):
        paths = [p for p, _ in _paths(raw) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _parent(raw, path)
        kind = draw(st.sampled_from(["value", "extreme", "drop", "rename", "add"]))
        if kind == "value":
            parent[path[-1]] = draw(values)
        elif kind == "extreme":  # a number, or a component of a vector, at an edge of its type
            numbers = [p for p, v in _paths(raw) if p and isinstance(v, (int, float)) and not isinstance(v, bool)]
            if numbers:
                where = draw(st.sampled_from(numbers))
                # a copy: sampled_from hands out the same [] and {} every time, and a later "add" appends to it,
                # which would change what the strategy draws in the next example (hypothesis: FlakyStrategyDefinition)
                _parent(raw, where)[where[-1]] = copy.deepcopy(draw(extremes))
        elif kind == "drop":
            del parent[path[-1]]
        elif kind == "rename" and isinstance(parent, dict):
            parent[draw(key_names)] = parent.pop(path[-1])
        elif kind == "add":
            target = parent[path[-1]]
            if isinstance(target, dict):
                target[draw(key_names)] = draw(values)
            elif isinstance(target, list):
                target.append(draw(values))
    return raw


def _expect_scene_or_scene_error(path):
    try:
        scene = pbf.load_scene(path)
    except SceneError as e:
        assert str(e).startswith(str(path)), e  # names the file
        return
    assert isinstance(scene, pbf.Scene)


@FUZZ
@given(raw=mutated_tables())
def test_mutated_tables_load_or_raise_scene_error(raw, tmp_path):
    p = tmp_path / "fuzz.toml"
    p.write_text(_dump(raw))
    _expect_scene_or_scene_error(p)


@st.composite
def mutated_text(draw):
    text = SCENES[draw(st.sampled_from(sorted(SCENES)))]
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        op = draw(st.sampled_from(["insert", "delete", "replace"]))
        piece = draw(st.one_of(st.sampled_from(list('[]{}="\'.,#\n\\ 0-+e')), st.text(max_size=3)))
        if op == "insert":
            text = text[:i] + piece + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + draw(st.integers(1, 8)):]
        else:
            text = text[:i] + piece + text[i + len(piece):]
    return text


@FUZZ
@given(text=mutated_text(), raw_bytes=st.booleans())
def test_mutated_syntax_loads_or_raises_scene_error(text, raw_bytes, tmp_path):
    p = tmp_path / "fuzz.toml"
    data = text.encode("utf-8", "surrogatepass")
    if raw_bytes:  # now and then bytes that are not UTF-8
        data = data[: len(data) // 2] + b"\xff\xfe" + data[len(data) // 2:]
    p.write_bytes(data)
    _expect_scene_or_scene_error(p)


@pytest.mark.parametrize("value", ["1e400", str(10**400), "[1e400, 0, 0]", "9223372036854775807"])
@pytest.mark.parametrize("key", ["simulation.fps", "particles.radius", "domain.upper", "simulation.max_speed"])
def test_extreme_numbers_load_or_raise_scene_error(key, value):
    from pbf_warp.scene import parse_override_value

    try:
        pbf.load_scene("dam_break", overrides={key: parse_override_value(value)})
    except SceneError:
        pass
