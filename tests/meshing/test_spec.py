"""The job description contract (shared/SPEC-FORMAT.md): what parses, what is rejected, where."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from meshing.errors import SpecError
from meshing.spec import (
    MAX_DEPTH,
    MAX_NODES,
    NODE_TYPES,
    MeshJob,
    Sphere,
    iter_nodes,
    job_schema,
    parse_job,
)

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"
BENCH = sorted((SHARED / "bench").glob("D*.json"))
EXAMPLES = sorted((ROOT / "examples").glob("*.json"))

SPHERE = {"type": "sphere", "center": [0, 0, 0], "radius": 1}


def job(domain=None, **top):
    doc = {"version": 1, "domain": domain or dict(SPHERE), "sizing": {"h": 0.1}}
    doc.update(top)
    return doc


def every_node_type():
    """One job that uses every node type once, with non-default values everywhere."""
    prims = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "name": "ball"},
        {"type": "box", "center": [0, 0, 0], "size": [1, 2, 3]},
        {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 2], "radius": 1, "height": 2},
        {"type": "cone", "base": [0, 0, -1], "axis": [0, 1, 0], "radius": 1, "height": 2},
        {"type": "torus", "center": [0, 0, 0], "axis": [1, 0, 0], "major": 1, "minor": 0.25},
        {"type": "ellipsoid", "center": [1, 0, 0], "radii": [1, 0.5, 0.25]},
    ]
    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    tetra = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    prims += [
        {"type": "contours", "sections": [{"z": 0, "loops": [square]}, {"z": 1, "loops": [square]}],
         "epsilon": 0.1, "axis": "x", "field": "centroids"},
        {"type": "points", "points": tetra, "normals": tetra[1:] + [[1, 1, 1]], "epsilon": 0.2},
        {"type": "soup", "vertices": tetra, "faces": [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]},
        {"type": "file", "path": "model.stl", "as": "soup", "epsilon": 0.05, "name": "scan"},
    ]  # fmt: skip
    half = {"type": "halfspace", "point": [0, 0, 0], "normal": [0, 0, 1], "name": "cut"}
    tree = {
        "type": "difference",
        "name": "part",
        "children": [
            {"type": "union", "children": prims},
            {
                "type": "translate",
                "offset": [0.5, 0, 0],
                "child": {
                    "type": "rotate",
                    "axis": [0, 1, 1],
                    "angle": 30,
                    "center": [1, 1, 1],
                    "child": {
                        "type": "scale",
                        "factor": 0.5,
                        "child": {
                            "type": "twist",
                            "axis": "y",
                            "rate": -12.5,
                            "child": {"type": "intersection", "children": [half, dict(SPHERE)]},
                        },
                    },
                },
            },
        ],
    }
    return job(
        tree,
        sizing={"h": 0.2, "fields": [{"region": dict(SPHERE), "h": 0.05, "grading": 0.5}]},
        options={
            "seed": 7,
            "max_iterations": 300,
            "optimize": False,
            "boundary": "fixed",
            "bounds": {"min": [-3, -3, -3], "max": [3, 3, 3.5]},
        },
        outputs=["vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl"],
    )


def nested(depth, kind="translate"):
    """A tree of ``depth`` nodes: ``depth - 1`` transforms (or unions) around one sphere."""
    node = dict(SPHERE)
    for _ in range(depth - 1):
        if kind == "translate":
            node = {"type": "translate", "offset": [0, 0, 0], "child": node}
        else:
            node = {"type": "union", "children": [node]}
    return node


def rejected(data):
    with pytest.raises(SpecError) as info:
        parse_job(data)
    err = info.value
    assert err.errors, "a SpecError must list (path, message) pairs"
    assert "\n" not in str(err)
    path, message = err.errors[0]
    # JSON syntax errors have no path to name ("$"); every other message leads with its path
    assert str(err).startswith(f"{path}: {message}") or (path == "$" and str(err) == message)
    return err


# --- what parses -------------------------------------------------------------------------------


@pytest.mark.skipif(not BENCH, reason="shared/bench is not beside the repository")
@pytest.mark.parametrize("path", BENCH, ids=lambda p: p.stem)
def test_benchmark_files_parse(path):
    parsed = parse_job(path)
    assert parsed.version == 1
    assert parsed == parse_job(path.read_text())
    assert parsed == parse_job(json.loads(path.read_text()))
    assert parsed == parse_job(parsed.model_dump(mode="json"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_parse(path):
    parsed = parse_job(path)
    assert parse_job(parsed.model_dump(mode="json")) == parsed
    bench = SHARED / "bench" / (path.stem.split("_")[0] + ".json")
    if bench.exists():
        assert parsed == parse_job(bench), "examples/D*.json are copies of the benchmark jobs"


def test_examples_include_the_benchmark_cases():
    assert {p.stem.split("_")[0] for p in EXAMPLES} >= {f"D{i}" for i in range(1, 8)}


@pytest.mark.skipif(not BENCH, reason="shared/bench is not beside the repository")
def test_published_schema_accepts_benchmark_files():
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(job_schema())
    for path in BENCH:
        validator.validate(json.loads(path.read_text()))


def test_schema_is_json_and_rejects_unknown_keys():
    schema = job_schema()
    json.dumps(schema, allow_nan=False)
    assert schema["additionalProperties"] is False
    assert set(schema["properties"]) == {"version", "domain", "sizing", "options", "outputs"}
    for name in NODE_TYPES:
        definition = schema["$defs"][NODE_TYPES[name].__name__]
        assert definition["additionalProperties"] is False
        assert definition["required"][0] == "type"


def test_round_trip_every_node_type():
    doc = every_node_type()
    parsed = parse_job(doc)
    assert {n.type for n in iter_nodes(parsed.domain)} == set(NODE_TYPES)
    dumped = parsed.model_dump(mode="json")
    assert parse_job(dumped) == parsed
    assert parse_job(json.dumps(dumped)) == parsed
    assert parsed.options.seed == 7 and parsed.options.bounds.max == (3.0, 3.0, 3.5)


def test_defaults():
    parsed = parse_job(job())
    assert parsed.options.seed == 0
    assert parsed.options.max_iterations is None
    assert parsed.options.optimize is True
    assert parsed.options.boundary == "slip"
    assert parsed.options.bounds is None
    assert parsed.outputs == ["vtu"]
    assert parsed.sizing.fields == []
    field = parse_job(job(sizing={"h": 1, "fields": [{"region": SPHERE, "h": 0.1}]}))
    assert field.sizing.fields[0].grading == 0.3
    rotate = parse_job(job({"type": "rotate", "axis": [0, 0, 1], "angle": 5, "child": SPHERE}))
    assert rotate.domain.center == (0.0, 0.0, 0.0)


def test_json_integers_are_accepted_for_floats():
    parsed = parse_job(job({"type": "sphere", "center": [1, 2, 3], "radius": 2}))
    assert parsed.domain.center == (1.0, 2.0, 3.0)
    assert isinstance(parsed.domain.radius, float)


def test_inputs_text_bytes_path_and_model(tmp_path):
    text = json.dumps(job())
    file = tmp_path / "job.json"
    file.write_text(text)
    parsed = parse_job(text)
    assert parse_job(text.encode()) == parsed
    assert parse_job(b"\xef\xbb\xbf" + text.encode()) == parsed
    assert parse_job(file) == parsed
    assert parse_job(parsed) is parsed
    with pytest.raises(FileNotFoundError):
        parse_job(tmp_path / "missing.json")
    with pytest.raises(TypeError):
        parse_job(42)


def test_python_callers_may_omit_the_tag():
    assert Sphere(center=(0, 0, 0), radius=1).type == "sphere"
    assert isinstance(
        MeshJob(version=1, domain=Sphere(center=(0, 0, 0), radius=1), sizing={"h": 1}), MeshJob
    )


# --- what is rejected, and where ---------------------------------------------------------------


def _at(doc, path):
    """The parent container and key of a dotted path like ``domain.children[1].radius``."""
    keys = []
    for part in path.replace("]", "").replace("[", ".").split("."):
        keys.append(int(part) if part.isdigit() else part)
    target = doc
    for key in keys[:-1]:
        target = target[key]
    return target, keys[-1]


def _two_children():
    return {"type": "union", "children": [dict(SPHERE), dict(SPHERE)]}


# fmt: off
CASES = [
    # (id, domain (None: one sphere), where to change, new value, expected error path, text)
    ("negative radius", _two_children(), "domain.children[1].radius", -1,
     "domain.children[1].radius", "must be > 0 (got -1)"),
    ("zero radius", None, "domain.radius", 0, "domain.radius", "must be > 0"),
    ("nan radius", None, "domain.radius", math.nan, "domain.radius", "finite"),
    ("inf radius", None, "domain.radius", math.inf, "domain.radius", "finite"),
    ("nan string", None, "domain.radius", "NaN", "domain.radius", "must be a number"),
    ("number string", None, "domain.radius", "1.5", "domain.radius", "must be a number"),
    ("bool radius", None, "domain.radius", True, "domain.radius", "must be a number"),
    ("nan in vector", None, "domain.center", [0, math.nan, 0], "domain.center[1]", "finite"),
    ("short vector", None, "domain.center", [0, 0], "domain.center", "3 numbers"),
    ("long vector", None, "domain.center", [0, 0, 0, 0], "domain.center", "3 numbers"),
    ("vector not array", None, "domain.center", 1, "domain.center", "3 numbers"),
    ("unknown key", _two_children(), "domain.children[0].colour", "red",
     "domain.children[0].colour", "unknown field"),
    ("unknown top key", None, "extra", 1, "extra", "unknown field"),
    ("unknown option", None, "options", {"seeds": 1}, "options.seeds", "unknown field"),
    ("unknown sizing key", None, "sizing.hmin", 1, "sizing.hmin", "unknown field"),
    ("unknown type", _two_children(), "domain.children[1].type", "blob",
     "domain.children[1].type", "unknown node type"),
    ("empty point cloud", None, "domain", {"type": "points", "points": [], "normals": []},
     "domain.points", "at least 4 items"),
    ("boolean face index", None, "domain",
     {"type": "soup", "vertices": [[0, 0, 0]] * 3, "faces": [[0, 1, True]]},
     "domain.faces[0][2]", "must be an integer"),
    ("file with two sources", None, "domain",
     {"type": "file", "path": "a.stl", "upload": "up_" + "0" * 24}, "domain", "exactly one of"),
    ("missing type", _two_children(), "domain.children[0]", {"radius": 1},
     "domain.children[0].type", "is required"),
    ("missing field", None, "domain", {"type": "sphere", "radius": 1}, "domain.center",
     "is required"),
    ("node not object", _two_children(), "domain.children[1]", 3, "domain.children[1]",
     "must be an object"),
    ("box size zero", None, "domain", {"type": "box", "center": [0, 0, 0], "size": [1, 0, 1]},
     "domain.size[1]", "must be > 0"),
    ("ellipsoid radius", None, "domain",
     {"type": "ellipsoid", "center": [0, 0, 0], "radii": [1, 1, -1]}, "domain.radii[2]", "> 0"),
    ("cylinder height", None, "domain",
     {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1], "radius": 1, "height": 0},
     "domain.height", "> 0"),
    ("cylinder zero axis", None, "domain",
     {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 0], "radius": 1, "height": 1},
     "domain.axis", "non-zero"),
    ("cone tiny axis", None, "domain",
     {"type": "cone", "base": [0, 0, 0], "axis": [1e-13, 0, 0], "radius": 1, "height": 1},
     "domain.axis", "non-zero"),
    ("cone radius", None, "domain",
     {"type": "cone", "base": [0, 0, 0], "axis": [0, 0, 1], "radius": -2, "height": 1},
     "domain.radius", "> 0"),
    ("halfspace zero normal", None, "domain",
     {"type": "halfspace", "point": [0, 0, 0], "normal": [0, 0, 0]}, "domain.normal", "non-zero"),
    ("torus major = minor", None, "domain",
     {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1], "major": 1, "minor": 1},
     "domain.minor", "must be < major"),
    ("torus major < minor", None, "domain",
     {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1], "major": 1, "minor": 2},
     "domain.minor", "must be < major"),
    ("torus zero axis", None, "domain",
     {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 0], "major": 2, "minor": 1},
     "domain.axis", "non-zero"),
    ("rotate zero axis", None, "domain",
     {"type": "rotate", "axis": [0, 0, 0], "angle": 1, "child": SPHERE}, "domain.axis", "non-zero"),
    ("rotate nan angle", None, "domain",
     {"type": "rotate", "axis": [0, 0, 1], "angle": math.nan, "child": SPHERE}, "domain.angle",
     "finite"),
    ("scale factor", None, "domain", {"type": "scale", "factor": 0, "child": SPHERE},
     "domain.factor", "> 0"),
    ("twist axis", None, "domain", {"type": "twist", "axis": [0, 0, 1], "rate": 1, "child": SPHERE},
     "domain.axis", "one of 'x', 'y' or 'z'"),
    ("translate no child", None, "domain", {"type": "translate", "offset": [0, 0, 0]},
     "domain.child", "is required"),
    ("deep child error", None, "domain",
     {"type": "translate", "offset": [0, 0, 0], "child": {"type": "scale", "factor": 1,
      "child": {"type": "sphere", "center": [0, 0, 0], "radius": -1}}},
     "domain.child.child.radius", "> 0"),
    ("empty union", None, "domain", {"type": "union", "children": []}, "domain.children",
     "at least 1 item"),
    ("empty intersection", None, "domain", {"type": "intersection", "children": []},
     "domain.children", "at least 1 item"),
    ("difference of one", None, "domain", {"type": "difference", "children": [SPHERE]},
     "domain.children", "at least 2 items"),
    ("empty name", None, "domain.name", "", "domain.name", "empty"),
    ("name not string", None, "domain.name", 5, "domain.name", "string"),
    ("sizing h zero", None, "sizing.h", 0, "sizing.h", "> 0"),
    ("sizing h string", None, "sizing.h", "0.1", "sizing.h", "must be a number"),
    ("field h", None, "sizing.fields", [{"region": SPHERE, "h": -1}], "sizing.fields[0].h", "> 0"),
    ("field grading", None, "sizing.fields", [{"region": SPHERE, "h": 1, "grading": 0}],
     "sizing.fields[0].grading", "> 0"),
    ("field region", None, "sizing.fields", [{"region": {"type": "cube"}, "h": 1}],
     "sizing.fields[0].region.type", "unknown node type"),
    ("version 2", None, "version", 2, "version", "must be 1"),
    ("version true", None, "version", True, "version", "integer"),
    ("version float", None, "version", 1.0, "version", "integer"),
    ("version string", None, "version", "1", "version", "integer"),
    ("seed negative", None, "options", {"seed": -1}, "options.seed", ">= 0"),
    ("seed float", None, "options", {"seed": 1.0}, "options.seed", "integer"),
    ("seed bool", None, "options", {"seed": True}, "options.seed", "integer"),
    ("iterations zero", None, "options", {"max_iterations": 0}, "options.max_iterations", ">= 1"),
    ("iterations big", None, "options", {"max_iterations": 10001}, "options.max_iterations",
     "<= 10000"),
    ("optimize int", None, "options", {"optimize": 1}, "options.optimize", "true or false"),
    ("optimize string", None, "options", {"optimize": "yes"}, "options.optimize", "true or false"),
    ("boundary", None, "options", {"boundary": "free"}, "options.boundary", "'slip' or 'fixed'"),
    ("bounds order", None, "options", {"bounds": {"min": [0, 0, 0], "max": [1, 0, 1]}},
     "options.bounds.max", "> min"),
    ("bounds nan", None, "options", {"bounds": {"min": [0, 0, math.inf], "max": [1, 1, 1]}},
     "options.bounds.min[2]", "finite"),
    ("bounds key", None, "options", {"bounds": {"min": [0, 0, 0], "max": [1, 1, 1], "lo": 0}},
     "options.bounds.lo", "unknown field"),
    ("output format", None, "outputs", ["vtu", "obj"], "outputs[1]", "one of"),
    ("output twice", None, "outputs", ["vtu", "vtu"], "outputs", "twice"),
    ("outputs not list", None, "outputs", "vtu", "outputs", "array"),
]
# fmt: on


@pytest.mark.parametrize(
    ("domain", "where", "value", "path", "text"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_rejections_name_their_path(domain, where, value, path, text):
    doc = job(copy.deepcopy(domain))
    parent, key = _at(doc, where)
    parent[key] = copy.deepcopy(value)
    err = rejected(doc)
    assert err.errors[0][0] == path, err.errors
    assert text in err.errors[0][1], err.errors
    # the same document as JSON text gives the same errors (NaN and Infinity as JSON literals)
    assert rejected(json.dumps(doc)).errors == err.errors


def test_message_of_the_example():
    doc = job({"type": "union", "children": [dict(SPHERE), dict(SPHERE, radius=-1)]})
    assert str(rejected(doc)) == "domain.children[1].radius: must be > 0 (got -1)"


def test_all_errors_are_listed():
    doc = job({"type": "sphere", "center": [0, 0], "radius": -1, "colour": 1}, sizing={"h": 0})
    paths = [p for p, _ in rejected(doc).errors]
    assert paths == ["domain.center", "domain.radius", "domain.colour", "sizing.h"]
    assert str(rejected(doc)).endswith("(and 3 more)")


def test_unknown_field_lists_the_allowed_ones():
    err = rejected(job(dict(SPHERE, radious=1)))
    assert err.errors[0][0] == "domain.radious"
    assert "radius" in err.errors[0][1] and "center" in err.errors[0][1]


def test_top_level_must_be_an_object():
    assert rejected("[1, 2]").errors[0][0] == "$"
    assert rejected("null").errors[0][0] == "$"


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ('{"version": 1,', "line 1 column"),
        ('{\n  "version": 1\n  "domain": {}\n}', "line 3 column"),
        ("", "line 1 column"),
        ('{"version": 1} trailing', "line 1 column"),
        (b"\xff\xfe{}", "line 1 column"),
    ],
)
def test_malformed_json_names_line_and_column(text, where):
    err = rejected(text)
    assert str(err).startswith("invalid JSON: ")
    assert where in str(err)
    assert err.errors[0][0] == "$"


# --- limits ------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["translate", "union"])
def test_depth_limit(kind):
    assert parse_job(job(nested(MAX_DEPTH, kind)))
    err = rejected(job(nested(MAX_DEPTH + 1, kind)))
    path, message = err.errors[0]
    step = ".child" if kind == "translate" else ".children[0]"
    assert path == "domain" + step * MAX_DEPTH
    assert f"deeper than {MAX_DEPTH}" in message
    assert err.code == "too_deep"


def test_depth_limit_applies_to_sizing_regions():
    doc = job(
        sizing={"h": 1, "fields": [{"region": SPHERE, "h": 1}, {"region": nested(33), "h": 1}]}
    )
    assert rejected(doc).errors[0][0].startswith("sizing.fields[1].region.child.child")


def test_depth_ten_thousand_as_dict_is_rejected_cleanly():
    err = rejected(job(nested(10_000)))
    assert f"deeper than {MAX_DEPTH}" in str(err)
    assert len(str(err)) < 400


def test_depth_ten_thousand_as_json_is_rejected_cleanly():
    depth = 10_000
    head = '{"type": "translate", "offset": [0, 0, 0], "child": ' * (depth - 1)
    text = '{"version": 1, "sizing": {"h": 1}, "domain": ' + head + json.dumps(SPHERE) + "}" * depth
    err = rejected(text)
    assert "nested too deeply" in str(err) and "line 1 column" in str(err)


def test_a_cycle_is_rejected_as_too_deep():
    node = {"type": "translate", "offset": [0, 0, 0]}
    node["child"] = node
    assert rejected(job(node)).code == "too_deep"


def test_node_count_limit():
    spheres = [dict(SPHERE) for _ in range(MAX_NODES - 1)]
    assert parse_job(job({"type": "union", "children": spheres}))  # exactly MAX_NODES nodes
    err = rejected(job({"type": "union", "children": spheres + [dict(SPHERE)]}))
    assert err.errors[0][0] == "domain"
    assert str(MAX_NODES) in err.errors[0][1]
    assert err.code == "too_many_nodes"


def test_node_count_includes_sizing_regions():
    spheres = [dict(SPHERE) for _ in range(MAX_NODES - 2)]
    region = {"type": "union", "children": [dict(SPHERE)]}
    assert parse_job(job({"type": "union", "children": spheres}))
    doc = job(
        {"type": "union", "children": spheres},
        sizing={"h": 1, "fields": [{"region": region, "h": 1}]},
    )
    err = rejected(doc)
    assert err.errors[0][0] == "sizing.fields[0].region"
    assert err.code == "too_many_nodes"


# --- the package's lazy re-exports -------------------------------------------------------------


def test_import_meshing_is_cheap():
    code = (
        "import sys, meshing; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('numpy', 'scipy', 'numba', 'pydantic', 'meshio', 'meshing')))"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "['meshing']"


def test_reexports_of_spec_and_errors():
    import meshing
    from meshing import errors, spec

    assert meshing.MeshJob is spec.MeshJob and meshing.parse_job is spec.parse_job
    assert meshing.SpecError is errors.SpecError and meshing.MeshingError is errors.MeshingError
    assert set(meshing.__all__) <= set(dir(meshing))
    with pytest.raises(AttributeError):
        meshing.no_such_name  # noqa: B018


def test_reexports_of_pipeline_and_io():
    from meshing import MeshResult, generate, write_mesh
    from meshing.io import write_mesh as io_write_mesh
    from meshing.pipeline import MeshResult as PipelineResult
    from meshing.pipeline import generate as pipeline_generate

    assert (generate, MeshResult, write_mesh) == (pipeline_generate, PipelineResult, io_write_mesh)


def test_over_long_data_arrays_are_refused_by_their_length_first():
    from meshing.spec import MAX_DATA_ITEMS

    vertices = [[0, 0, 0]] * (MAX_DATA_ITEMS + 1)
    vertices[5] = "not a vertex"  # never looked at: the length alone decides
    doc = job({"type": "soup", "vertices": vertices, "faces": [[0, 1, 2]]})
    with pytest.raises(SpecError) as err:
        parse_job(doc)
    assert err.value.errors == [
        ("domain.vertices", f"must have at most {MAX_DATA_ITEMS} items (got {MAX_DATA_ITEMS + 1})")
    ]


@pytest.mark.parametrize("bad_type", [[], {"x": 1}, 3, None, True])
def test_unhashable_or_odd_type_tags_are_invalid_not_crashes(bad_type):
    with pytest.raises(SpecError) as err:
        parse_job(job({"type": bad_type, "points": []}))
    assert err.value.errors[0][0].startswith("domain")


def _raw(doc) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


def test_over_long_arrays_in_text_are_refused_before_parsing_them():
    """A document of megabytes: arrays of more than MAX_DATA_ITEMS items are found on the bytes
    and refused at their JSON path without being parsed (their items are never looked at);
    brackets and commas inside strings, escaped quotes among them, do not count."""
    from meshing.spec import MAX_DATA_ITEMS

    tricky = 'a"[[,,]' + "\\\\" + '"\\\\\\"{'  # quotes, an escaped one, brackets, backslashes
    soup = {
        "type": "soup",
        "name": "s",
        "vertices": [[0, 0, 0]] * (MAX_DATA_ITEMS + 1),
        "faces": [[0, 1, 2]],
    }
    cloud = {"type": "points", "points": [[1, 2, 3]] * (MAX_DATA_ITEMS + 7), "normals": [[0, 0, 1]]}
    ball = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "name": tricky}
    doc = job({"type": "union", "name": tricky, "children": [ball, soup, cloud]})
    # not even JSON inside a long array: its items are never parsed
    raw = _raw(doc).replace(b'"vertices":[[0,0,0]', b'"vertices":[[0,0,x]', 1)
    with pytest.raises(SpecError) as err:
        parse_job(raw)
    assert err.value.code == "invalid_spec"
    assert err.value.errors == [
        ("domain.children[1].vertices", f"must have at most {MAX_DATA_ITEMS} items (got "
         f"{MAX_DATA_ITEMS + 1})"),
        ("domain.children[2].points", f"must have at most {MAX_DATA_ITEMS} items (got "
         f"{MAX_DATA_ITEMS + 7})"),
    ]  # fmt: skip


def test_long_array_scan_edge_cases():
    from meshing.spec import MAX_DATA_ITEMS, _long_arrays

    at_limit = _raw(job({"type": "soup", "vertices": [[0, 0, 0]] * MAX_DATA_ITEMS,
                         "faces": [[0, 1, 2]] * MAX_DATA_ITEMS}))  # fmt: skip
    assert _long_arrays(at_limit, MAX_DATA_ITEMS) == []
    # one array nested in another: only the outer one is reported
    nested = _raw({"a": [[0] * (MAX_DATA_ITEMS + 1)] + [1] * MAX_DATA_ITEMS})
    (span,) = _long_arrays(nested, MAX_DATA_ITEMS)
    assert span[0] == nested.index(b"[") and span[1] == len(nested) - 1
    assert span[2] == MAX_DATA_ITEMS + 1
    # a long array inside a string is no array; unbalanced text is left to the parser
    in_string = _raw({"a": "[" + "0," * (MAX_DATA_ITEMS + 1) + "]"})
    assert _long_arrays(in_string, MAX_DATA_ITEMS) == []
    assert _long_arrays(in_string[:-1], MAX_DATA_ITEMS) == []
    with pytest.raises(SpecError) as err:
        parse_job(_raw(job(SPHERE))[:-1] + b" " * (2 * MAX_DATA_ITEMS))
    assert err.value.code == "invalid_json"
    # the same refusal for JSON text given as str
    over = job({"type": "points", "points": [[0, 0, 0]] * (MAX_DATA_ITEMS + 1),
                "normals": [[0, 0, 1]]})  # fmt: skip
    with pytest.raises(SpecError) as err:
        parse_job(json.dumps(over))
    assert err.value.errors[0][0] == "domain.points"
