"""Every manifest field, given a value of the wrong type, ends in one line and exit 5.

A hostile author can write any JSON into rig.json and recompute both digests. For every
field path of a real manifest (each key of each object, and the first element of each
list), the value is replaced by values of other JSON types (null, booleans, numbers
small, huge and beyond float range, strings, lists, objects, nested junk), the package
digest recomputed, and ``neuralmls inspect`` and ``neuralmls deform`` run. Each ends in
exit 5 with one ``neuralmls: error`` line naming the field (never exit 70, never a
traceback, nothing written), or succeeds where the value happens to be valid. A value
of another JSON type than the real one must be refused, except in the free-form records
(the training record's contents, the model's informational fields), where ``inspect``
must still succeed and print its summary.
"""

import json
import zipfile

import pytest

from neuralmls.cli import main

from conftest import _train, rewrite_rig, tree_hashes

HUGE = 10 ** 400  # an integer beyond float range (JSON allows it)
NESTED = [[[{"a": [[{"b": None}]]}]]]
WRONG = [None, True, False, 0, -1, 0.5, 1e308, -1e308, HUGE, "", "x", [], [1], ["x", None],
         {}, {"a": 1}, NESTED]

# Fields whose contents are a free-form record or are informational only (not read by
# the runtime; the summary shows what it can): any value is accepted there.
FREE_FORM = ("training.", "model.inputs", "model.outputs", "model.parity_error",
             "model.parity_max_abs", "model.parity_points", "model.file")
# Fields where null is a valid value (it means: none)
NULLABLE = ("defaults.lock_radius", "defaults.lock", "asset.path")


@pytest.fixture(scope="module")
def small_rig(tmp_path_factory, teapot_paths):
    """A quickly trained teapot rig with a narrow network (every case re-writes it)."""
    folder = tmp_path_factory.mktemp("fields")
    out = folder / "small.rig"
    _train(teapot_paths[0], teapot_paths[1], out, hidden=16, max_steps=10, samples=256)
    return out


def _manifest(rig):
    with zipfile.ZipFile(rig) as zf:
        return json.loads(zf.read("rig.json"))


def _paths(value, prefix=""):
    """(dotted path with [i] for list elements, the value) of every field below ``value``."""
    if isinstance(value, dict):
        items = [(f"{prefix}.{k}" if prefix else k, v) for k, v in value.items()]
    elif isinstance(value, list) and value:
        items = [(f"{prefix}[0]", value[0])]
    else:
        return []
    out = []
    for path, v in items:
        out.append((path, v))
        out.extend(_paths(v, path))
    return out


def _set(manifest, path, value):
    """A copy of ``manifest`` with the field at ``path`` replaced by ``value``."""
    m = json.loads(json.dumps(manifest))
    node, parts = m, path.replace("[0]", ".[0]").split(".")
    for part in parts[:-1]:
        node = node[0] if part == "[0]" else node[part]
    last = parts[-1]
    if last == "[0]":
        node[0] = value
    else:
        node[last] = value
    return m


def _json_type(value):
    if isinstance(value, bool) or value is None:
        return type(value)
    return (int, float) if isinstance(value, (int, float)) else type(value)


def _names_the_field(path, error):
    """Whether an error line names the field or the object holding it (the path without
    list indices, or its parent when the check covers the whole object)."""
    parts = path.split("[")[0].split(".")
    names = {".".join(parts[:n]) for n in range(min(2, len(parts)), len(parts) + 1)}
    return any(n in error or n.replace("_", " ") in error for n in names)


def _run(ws, capsys, argv):
    before = tree_hashes(ws)
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and rc != 70, (argv, err)
    if rc != 0:
        assert tree_hashes(ws) == before  # nothing written
    return rc, out, lines


# The checked fields of a real manifest (the coverage test below keeps this list whole)
FIELDS = [
    "created_by", "space", "control_points", "control_points.names",
    "control_points.names[0]", "control_points.positions", "control_points.positions[0]",
    "control_points.positions[0][0]", "normalization", "normalization.center",
    "normalization.center[0]", "normalization.scale", "defaults", "defaults.temperature",
    "defaults.mode", "defaults.lock", "defaults.lock.form", "defaults.lock.radius",
    "defaults.lock.radius[0]", "model",
    "model.architecture", "model.encoding", "model.encoding.type", "model.opset",
    "model.sha256", "model.bytes", "training", "asset", "asset.path", "asset.vertex_count",
    "asset.bounds", "asset.bounds[0]", "asset.bounds[0][0]", "asset.points_sha256", "format",
    "format_version",
]
# ... and those of a Fourier-feature, quantised rig (its records, on the same graph: the
# manifest is read before the graph)
FOURIER_QUANTISED = ["model.encoding.sigma", "model.encoding.frequencies", "model.quantization",
                     "model.quantization.type", "model.quantization.speedup",
                     "model.quantization.max_abs_weight_difference",
                     "model.quantization.max_deformation_difference_over_bbox_diagonal"]


def _fourier_quantised(m):
    model = dict(m["model"], encoding={"type": "fourier", "sigma": 2.0, "frequencies": 16},
                 quantization={"type": "int8-dynamic", "speedup": 3.5,
                               "max_abs_weight_difference": 0.03,
                               "max_deformation_difference_over_bbox_diagonal": 0.001,
                               "measured_on": "test"})
    return dict(m, model=model)


def test_the_field_list_covers_a_real_manifest(small_rig):
    """Every field of a freshly trained rig is either in the list the strict cases are
    built from or free-form (so a field added by the exporters is not forgotten here)."""
    seen = {p for p, _ in _paths(_manifest(small_rig))} - {"package_sha256"}
    uncovered = sorted(p for p in seen - set(FIELDS) if not p.startswith(FREE_FORM))
    assert not uncovered, f"add these manifest fields to the test: {uncovered}"


def _workspace(tmp_path, teapot_paths, monkeypatch):
    import shutil
    shutil.copy(teapot_paths[0], tmp_path / "teapot.obj")
    shutil.copy(teapot_paths[1], tmp_path / "cp.json")
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("path", FIELDS + FOURIER_QUANTISED)
def test_wrong_types_in_a_manifest_field(small_rig, teapot_paths, tmp_path, monkeypatch, capsys,
                                         path):
    _workspace(tmp_path, teapot_paths, monkeypatch)
    manifest = _manifest(small_rig)
    if path in FOURIER_QUANTISED:
        manifest = _fourier_quantised(manifest)
        rewrite_rig(small_rig, tmp_path / "base.rig", manifest=_fourier_quantised)
        rc, out, lines = _run(tmp_path, capsys, ["inspect", "base.rig"])
        assert rc == 0 and "quantised      int8-dynamic" in out and "fourier (sigma 2" in out
    real = dict(_paths(manifest))[path]
    refused = 0
    for value in WRONG:
        if value == real and type(value) is type(real):
            continue
        rewrite_rig(small_rig, tmp_path / "bad.rig",
                    manifest=lambda m, v=value: _set(_fourier_quantised(m) if path in
                                                     FOURIER_QUANTISED else m, path, v))
        rc, out, lines = _run(tmp_path, capsys, ["inspect", "bad.rig"])
        case = f"{path} = {json.dumps(value)[:60]}"
        other_type = _json_type(value) != _json_type(real) and not (
            value is None and path in NULLABLE)
        if other_type:
            assert rc == 5, (case, rc, lines)
        assert rc in (0, 5), (case, rc, lines)
        if rc == 5:
            refused += 1
            errors = [ln for ln in lines if ln.startswith("neuralmls")]
            assert len(lines) == 1 and len(errors) == 1, (case, lines)
            assert _names_the_field(path, errors[0]), (case, errors)
        rc2, _, lines2 = _run(tmp_path, capsys,
                              ["deform", "bad.rig", "teapot.obj", "-d", "cp.json:long_spout",
                               "-o", "o.obj", "-q"])
        if rc == 5:  # deform refuses the rig with the same line
            assert rc2 == 5 and lines2 == lines, (case, lines2)
        elif rc2 == 0:  # a valid value: the rig deforms (or, e.g. for a renamed control
            (tmp_path / "o.obj").unlink()  # point, the deformation file no longer fits it)
        else:
            assert len(lines2) == 1 and rc2 == 4, (case, rc2, lines2)
    assert refused, f"no wrong value of {path} was refused"


def test_free_form_fields_take_anything(small_rig, teapot_paths, tmp_path, monkeypatch, capsys):
    """Every free-form field of a real manifest (the training record's contents, the
    model's informational fields), set to values of every type: inspect still prints the
    summary, and the rig deforms."""
    _workspace(tmp_path, teapot_paths, monkeypatch)
    paths = [p for p, _ in _paths(_manifest(small_rig)) if p.startswith(FREE_FORM)]
    assert "training.loss_curve[0][0]" in paths and "model.inputs.points[0]" in paths
    for path in paths:
        for value in (None, True, HUGE, -1e308, "x\ny", [], {"a": 1}, NESTED):
            rewrite_rig(small_rig, tmp_path / "odd.rig",
                        manifest=lambda m, v=value, p=path: _set(m, p, v))
            rc, out, lines = _run(tmp_path, capsys, ["inspect", "odd.rig"])
            assert rc == 0 and "NeuralMLS rig" in out and not lines, (path, value, lines)
    rc, _, lines = _run(tmp_path, capsys, ["deform", "odd.rig", "teapot.obj", "-d",
                                           "cp.json:long_spout", "-o", "o.obj", "-q"])
    assert rc == 0, lines


def test_defaults_as_a_list_is_a_rig_error(small_rig, tmp_path, monkeypatch, capsys):
    """The case reported: ``"defaults": [1]`` with valid digests (was exit 70,
    'internal error: AttributeError')."""
    monkeypatch.chdir(tmp_path)
    rewrite_rig(small_rig, tmp_path / "bad.rig", manifest=lambda m: dict(m, defaults=[1]))
    rc, _, lines = _run(tmp_path, capsys, ["inspect", "bad.rig"])
    assert rc == 5 and lines == ["neuralmls: error: bad.rig: defaults must be a JSON object"]


def test_free_form_training_record_is_summarised_defensively(small_rig, tmp_path, monkeypatch,
                                                             capsys):
    """A training record of strange values: inspect prints '?' for what it cannot show."""
    monkeypatch.chdir(tmp_path)

    def odd(m):
        return dict(m, training={"lr": "fast", "steps": [1, 2], "confidence": ["x"],
                                 "seconds": HUGE, "objective": "a\nb", "final_loss": None})

    rewrite_rig(small_rig, tmp_path / "odd.rig", manifest=odd)
    rc, out, lines = _run(tmp_path, capsys, ["inspect", "odd.rig"])
    assert rc == 0 and not lines
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("training"))
    assert line.strip() == ("training       ? objective, ? steps (max None), lr ?, seed None, "
                            "final loss ?, min confidence ? at T = 1, ? s")
