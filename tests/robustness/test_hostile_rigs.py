"""A rig or a weight-cache entry is code: hostile ones end in one line, never run.

Graphs outside what the exporters write, zip archives outside the format, packages whose
manifest was edited, digests that do not match the one a user trusts, cache entries
that lie (with their sha256 recomputed), and unusable cache folders. Each case checks
the exit code, one line, no traceback, nothing written and inputs unchanged (see
``_check`` in test_hostile_inputs.py); cache cases check the deformation is unchanged.
"""

import errno
import hashlib
import json
import os
import struct
import threading
import zipfile

import numpy as np
import pytest

from neuralmls.cli import main
from neuralmls.runtime.rig_format import package_digest

from conftest import tree_hashes
import test_hostile_inputs
from test_hostile_inputs import D, _check, _rig_parts

ws = test_hostile_inputs.ws  # the shared workspace fixture: teapot.obj, cp.json, t.rig

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

INSPECT = ["inspect", "bad.rig"]
DEFORM = ["deform", "bad.rig", "teapot.obj", "-d", D, "-o", "o.obj"]
INT64_MAX = (1 << 63) - 1


def _sealed(manifest, model):
    """The manifest an author who recomputes every checksum would write."""
    m = dict(manifest, model=dict(manifest["model"], sha256=hashlib.sha256(model).hexdigest(),
                                  bytes=len(model)))
    return dict(m, package_sha256=package_digest(m, model))


def _write(path, members, compression=zipfile.ZIP_STORED, comment=b""):
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        zf.comment = comment
        for name, data in members:
            zf.writestr(name, data)


def _rig_with_model(ws, model_bytes):
    manifest, _ = _rig_parts(ws)
    _write(ws / "bad.rig", [("rig.json", json.dumps(_sealed(manifest, model_bytes))),
                            ("model.onnx", model_bytes)])


def _graph(ws):
    return onnx.load_from_string(_rig_parts(ws)[1])


def _init(name, array):
    return numpy_helper.from_array(np.asarray(array), name)


def _rewire(g, old, new):
    for node in g.node:
        node.input[:] = [new if i == old else i for i in node.input]


# --------------------------------------------------------------------------- graphs
def g_loop(m):
    """weights depend on a Loop of INT64_MAX trips (hangs onnxruntime forever)."""
    body = helper.make_graph(
        [helper.make_node("Identity", ["c_in"], ["c_out"]),
         helper.make_node("Identity", ["v_in"], ["v_out"])], "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("c_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_in", TensorProto.FLOAT, None)],
        [helper.make_tensor_value_info("c_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", TensorProto.FLOAT, None)])
    m.graph.initializer.extend([_init("trips", np.array(INT64_MAX, np.int64)),
                                _init("yes", np.array(True))])
    _rewire(m.graph, "logits", "looped")
    m.graph.node.insert(len(m.graph.node) - 2,
                        helper.make_node("Loop", ["trips", "yes", "logits"], ["looped"], body=body))


def g_constant_of_shape(m):
    """a ConstantOfShape allocating 2 GB per evaluation."""
    m.graph.initializer.append(_init("big_shape", np.array([1, 1 << 29], np.int64)))
    m.graph.node.append(helper.make_node("ConstantOfShape", ["big_shape"], ["big"],
                                         value=helper.make_tensor("v", TensorProto.FLOAT, [1], [0.0])))


def g_expand(m):
    m.graph.initializer.append(_init("shape", np.array([1 << 20, 1 << 20], np.int64)))
    m.graph.node.append(helper.make_node("Expand", ["logits", "shape"], ["huge"]))


def g_quadratic_gemm(m):
    """an allowed op with a data (not constant) right-hand side: [N, N] per chunk."""
    m.graph.node.append(helper.make_node("Gemm", ["h0", "h0"], ["gram"], transB=1))


def g_concat_doubling(m):
    """allowed ops whose width doubles 24 times: 8 * 2^24 values per point."""
    prev = "logits"
    for i in range(24):
        m.graph.node.append(helper.make_node("Concat", [prev, prev], [f"twice{i}"], axis=1))
        prev = f"twice{i}"


def g_wide_initializer(m):
    m.graph.initializer.append(_init("wide", np.zeros((3, 20000), np.float32)))
    m.graph.node.append(helper.make_node("MatMul", ["u", "wide"], ["very_wide"]))


def g_declared_not_held(m):
    """an initializer declaring 2^40 values while holding 4 bytes."""
    t = _init("liar", np.zeros(1, np.float32))
    t.dims[:] = [1 << 20, 1 << 20]
    m.graph.initializer.append(t)


def g_external_data(m):
    """an initializer whose bytes onnxruntime would read from another file on this machine."""
    t = next(t for t in m.graph.initializer if t.name == "b2")
    t.ClearField("raw_data")
    t.data_location = TensorProto.EXTERNAL
    t.external_data.add(key="location", value="/etc/passwd")


def g_custom_domain(m):
    m.opset_import.append(helper.make_opsetid("evil.ops", 1))
    node = next(n for n in m.graph.node if n.op_type == "Relu")
    node.domain = "evil.ops"


def g_subgraph_attribute(m):
    node = next(n for n in m.graph.node if n.op_type == "Relu")
    node.attribute.append(helper.make_attribute("then_branch", helper.make_graph([], "g", [], [])))


def g_function(m):
    m.functions.append(helper.make_function("evil", "F", ["x"], ["y"],
                                            [helper.make_node("Identity", ["x"], ["y"])],
                                            [helper.make_opsetid("", 17)]))


def g_nan_bias(m):
    t = next(t for t in m.graph.initializer if t.name == "b2")
    t.CopyFrom(_init("b2", np.full(tuple(t.dims), np.nan, np.float32)))


def g_wrong_k(m):
    """logits of k + 1 columns while the output is declared [N, k]."""
    for name, shape in (("W2", None), ("b2", None)):
        t = next(t for t in m.graph.initializer if t.name == name)
        arr = numpy_helper.to_array(t)
        t.CopyFrom(_init(name, np.concatenate([arr, arr[:1]])))
        del shape


def g_extra_input(m):
    m.graph.input.append(helper.make_tensor_value_info("evil", TensorProto.FLOAT, [1]))


def g_batch_axis_rows(m):
    """N + 1 rows: Concat along the batch axis."""
    m.graph.initializer.append(_init("row", np.zeros((1, 8), np.float32)))
    _rewire(m.graph, "logits", "more_rows")
    m.graph.node.insert(len(m.graph.node) - 2,
                        helper.make_node("Concat", ["logits", "row"], ["more_rows"], axis=0))


GRAPHS = {
    "loop-int64-max-trips": (g_loop, "attribute 'body' holds a subgraph"),
    "constant-of-shape-2gb": (g_constant_of_shape, "attribute 'value' holds a tensor"),
    "expand-to-2^40": (g_expand, "data type 7"),
    "gemm-on-data-quadratic": (g_quadratic_gemm, "Gemm weight must be a 2-D initializer"),
    "concat-doubling-width": (g_concat_doubling, "features per point"),
    "initializer-20000-wide": (g_wide_initializer, "20000 features per point"),
    "initializer-declares-2^40-values": (g_declared_not_held, "holds 1 values"),
    "initializer-external-data": (g_external_data, "stored outside the model"),
    "custom-operator-domain": (g_custom_domain, "imports operator domain 'evil.ops'"),
    "subgraph-attribute": (g_subgraph_attribute, "attribute 'then_branch' holds a subgraph"),
    "model-local-function": (g_function, "field 25"),
    "nan-initializer": (g_nan_bias, "NaN or infinite values"),
    "k-plus-one-logits": (g_wrong_k, "expected float32 [N, 8]"),
    "extra-graph-input": (g_extra_input, "inputs are (points, temperature, evil)"),
    "concat-on-batch-axis": (g_batch_axis_rows, "Concat must join along the second axis"),
}


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_graph_outside_the_exported_family(ws, capsys, monkeypatch, name):
    build, text = GRAPHS[name]
    m = _graph(ws)
    build(m)
    _rig_with_model(ws, m.SerializeToString())
    for argv in (INSPECT, DEFORM):  # inspect first: today's code accepts these, deform may hang
        _check(ws, capsys, argv, 5, text, monkeypatch.chdir)


def test_protobuf_merged_second_graph(ws, capsys, monkeypatch):
    """A second ``graph`` field: protobuf merges it into the first, a naive reader sees one."""
    extra = onnx.ModelProto()
    extra.graph.node.append(helper.make_node("Identity", ["weights"], ["leak"]))
    _rig_with_model(ws, _rig_parts(ws)[1] + extra.SerializeToString())
    for argv in (INSPECT, DEFORM):
        _check(ws, capsys, argv, 5, "repeats its field 'graph'", monkeypatch.chdir)


def test_logits_overflowing_to_inf_are_a_rig_error(ws, capsys, monkeypatch):
    """Finite weights whose products overflow float32: caught on the network's output."""
    m = _graph(ws)
    for name, value in (("W2", 1e36), ("b2", 3.4e38)):  # h1 >= 0 (ReLU): logits overflow
        t = next(t for t in m.graph.initializer if t.name == name)
        t.CopyFrom(_init(name, np.full(tuple(t.dims), value, np.float32)))
    _rig_with_model(ws, m.SerializeToString())
    _check(ws, capsys, DEFORM, 5, "NaN or infinite logits", monkeypatch.chdir)


@pytest.mark.parametrize("rows", [-1, +1])
def test_engine_output_shape_is_checked(ws, rows):
    """Whatever evaluates the graph, an output of the wrong shape is a RigError."""
    from neuralmls.runtime.errors import RigError
    from neuralmls.runtime import Rig
    rig = Rig.load(ws / "t.rig", cache=None, engine="onnxruntime")

    class Session:
        def run(self, names, feeds):
            return [np.zeros((len(feeds["points"]) + rows, rig.k), np.float32)]

    rig.engine_named("onnxruntime").session = Session()
    with pytest.raises(RigError, match=r"returned shape \(\d+, 8\) for \d+ points"):
        rig.weights(rig.control_points)


def test_onnxruntime_logs_never_reach_stderr(ws, capfd, monkeypatch):
    """A graph onnxruntime fails to run (let past the allow-list here): only our line."""
    import neuralmls.runtime.rig as rig_module
    monkeypatch.setattr(rig_module, "check_graph", lambda model, k: None)
    model = _graph(ws)  # u -> [-1, 7] -> [-1, 3]: fails at run time for 512-point chunks
    model.graph.initializer.extend([_init("by7", np.array([-1, 7], np.int64)),
                                    _init("by3", np.array([-1, 3], np.int64))])
    _rewire(model.graph, "u", "u3")
    model.graph.node.insert(2, helper.make_node("Reshape", ["u", "by7"], ["u7"]))
    model.graph.node.insert(3, helper.make_node("Reshape", ["u7", "by3"], ["u3"]))
    _rig_with_model(ws, model.SerializeToString())
    monkeypatch.chdir(ws)
    before = tree_hashes(ws)
    rc = main(DEFORM + ["--engine", "onnxruntime"])
    err = capfd.readouterr().err  # file-descriptor level: onnxruntime's C++ logger included
    assert rc == 5, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "the model failed to evaluate" in lines[0], err
    assert tree_hashes(ws) == before


def test_every_exported_variant_is_accepted(ws, tmp_path):
    """The allow-list admits the plain, int8 and (via other depths) exported graphs."""
    from neuralmls.runtime import Rig
    from neuralmls.runtime.graph_check import check_graph
    assert main(["quantize", str(ws / "t.rig"), "-o", str(tmp_path / "q.rig"), "-q"]) == 0
    q = Rig.load(tmp_path / "q.rig", cache=None)
    assert "MatMulInteger" in q.graph.ops and "DynamicQuantizeLinear" in q.graph.ops
    m = _graph(ws)  # one more hidden layer, as the piecewise engine allows
    g = m.graph
    w1 = next(t for t in g.initializer if t.name == "W1")
    g.initializer.extend([_init("W1b", numpy_helper.to_array(w1)),
                          _init("b1b", np.zeros(w1.dims[0], np.float32))])
    _rewire(g, "h1", "h1b")
    g.node.insert(6, helper.make_node("Gemm", ["h1", "W1b", "b1b"], ["h1b_pre"], transB=1))
    g.node.insert(7, helper.make_node("Relu", ["h1b_pre"], ["h1b"]))
    assert check_graph(m.SerializeToString(), 8).ops["Gemm"] == 4


# --------------------------------------------------------------------------- zip archives
def _members(ws):
    manifest, model = _rig_parts(ws)
    return [("rig.json", json.dumps(manifest).encode()), ("model.onnx", model)]


def _patch_flags(data, name, bit):
    """Set a general-purpose flag bit of member ``name`` in its local and central headers."""
    data = bytearray(data)
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        pos = 0
        while (pos := data.find(sig, pos)) >= 0:
            n_off = 26 if sig == b"PK\x03\x04" else 28
            head = 30 if sig == b"PK\x03\x04" else 46
            nlen = struct.unpack_from("<H", data, pos + n_off)[0]
            if data[pos + head:pos + head + nlen] == name.encode():
                flags = struct.unpack_from("<H", data, pos + off)[0]
                struct.pack_into("<H", data, pos + off, flags | bit)
            pos += 4
    return bytes(data)


def _declare_size(data, name, size):
    """Make the central directory declare ``size`` bytes for member ``name``."""
    data = bytearray(data)
    pos = data.find(b"PK\x01\x02")
    while pos >= 0:
        nlen = struct.unpack_from("<H", data, pos + 28)[0]
        if data[pos + 46:pos + 46 + nlen] == name.encode():
            struct.pack_into("<LL", data, pos + 20, size, size)
        pos = data.find(b"PK\x01\x02", pos + 4)
    return bytes(data)


def z_deflated(ws):
    _write(ws / "bad.rig", _members(ws), compression=zipfile.ZIP_DEFLATED)


def z_duplicate_manifest(ws):
    (manifest, model) = _members(ws)
    with pytest.warns(UserWarning):  # zipfile itself warns about the duplicate name
        _write(ws / "bad.rig", [manifest, model, ("rig.json", b'{"format": "x"}')])


def z_extra_member(ws):
    _write(ws / "bad.rig", _members(ws) + [("notes.txt", b"hello")])


def z_member_with_path(ws):
    manifest, model = _members(ws)
    _write(ws / "bad.rig", [("../rig.json", manifest[1]), model])


def z_nul_in_name(ws):
    """'model.onnx\\0.exe': zipfile shows 'model.onnx', other tools the whole name."""
    manifest, model = _members(ws)
    _write(ws / "bad.rig", [manifest, ("model.onnx#.exe", model[1])])
    (ws / "bad.rig").write_bytes((ws / "bad.rig").read_bytes().replace(b"model.onnx#", b"model.onnx\x00"))


def z_encrypted_flag(ws):
    _write(ws / "bad.rig", _members(ws))
    (ws / "bad.rig").write_bytes(_patch_flags((ws / "bad.rig").read_bytes(), "rig.json", 0x1))


def z_comment(ws):
    _write(ws / "bad.rig", _members(ws), comment=b"see https://example.invalid")


def z_comment_fake_directory(ws):
    """a comment holding an end-of-directory signature: readers disagree on the directory."""
    _write(ws / "bad.rig", _members(ws), comment=b"PK\x05\x06" + b"\x00" * 18)


def z_extra_field(ws):
    manifest, model = _members(ws)
    with zipfile.ZipFile(ws / "bad.rig", "w") as zf:
        info = zipfile.ZipInfo("rig.json")
        info.extra = struct.pack("<HH", 0xCAFE, 4) + b"evil"
        zf.writestr(info, manifest[1])
        zf.writestr(*model)


def z_declares_4gib(ws):
    _write(ws / "bad.rig", _members(ws))
    (ws / "bad.rig").write_bytes(_declare_size((ws / "bad.rig").read_bytes(), "model.onnx",
                                               0xF0000000))


def z_prepended_bytes(ws):
    _write(ws / "bad.rig", _members(ws))
    (ws / "bad.rig").write_bytes(b"#!/bin/sh\necho polyglot\n" + (ws / "bad.rig").read_bytes())


def z_out_of_order(ws):
    _write(ws / "bad.rig", list(reversed(_members(ws))))


def z_oversized_file(ws):
    with open(ws / "bad.rig", "wb") as fh:  # sparse: costs no disk
        fh.truncate(300 << 20)


ZIPS = {
    "compressed-members": (z_deflated, "is compressed (method 8)"),
    "two-rig-json-members": (z_duplicate_manifest, "member rig.json appears 2 times"),
    "unexpected-member": (z_extra_member, "unexpected member 'notes.txt'"),
    "member-name-with-path": (z_member_with_path, "unexpected member '../rig.json'"),
    "member-name-with-nul": (z_nul_in_name, "unexpected member 'model.onnx\\x00.exe'"),
    "encrypted-flag": (z_encrypted_flag, "member rig.json is encrypted"),
    "archive-comment": (z_comment, "the archive has a comment"),
    "comment-with-a-fake-directory": (z_comment_fake_directory, "unexpected bytes before the first"),
    "member-extra-field": (z_extra_field, "member rig.json has an extra field"),
    "member-declares-3.75-gib": (z_declares_4gib, "member model.onnx declares 4026531840 bytes"),
    "bytes-before-first-member": (z_prepended_bytes, "unexpected bytes before the first member"),
    "members-out-of-order": (z_out_of_order, "members are out of order"),
    "file-over-the-size-limit": (z_oversized_file, "MiB are accepted"),
}


@pytest.mark.parametrize("name", sorted(ZIPS))
def test_zip_outside_the_format(ws, capsys, monkeypatch, name):
    build, text = ZIPS[name]
    build(ws)
    for argv in (INSPECT, DEFORM):
        _check(ws, capsys, argv, 5, text, monkeypatch.chdir)


def test_fifo_as_rig_does_not_block(ws, capsys, monkeypatch):
    os.mkfifo(ws / "bad.rig")
    result = {}
    worker = threading.Thread(target=lambda: result.update(rc=main(INSPECT)), daemon=True)
    monkeypatch.chdir(ws)
    worker.start()
    worker.join(20)
    if worker.is_alive():  # unblock the reader so the thread ends, then fail
        with open(ws / "bad.rig", "wb"):
            pass
        worker.join(5)
        pytest.fail("reading a FIFO as a rig blocked")
    err = capsys.readouterr().err
    assert result["rc"] == 5 and len(err.splitlines()) == 1
    assert "is a FIFO (named pipe), not a regular file" in err


# --------------------------------------------------------------------------- checksums
def test_edited_control_point_is_detected(ws, capsys, monkeypatch):
    """An edit to rig.json alone (model untouched) changes the output: the digest covers it."""
    manifest, model = _rig_parts(ws)
    manifest["control_points"]["positions"][0][1] += 0.05
    _write(ws / "bad.rig", [("rig.json", json.dumps(manifest)), ("model.onnx", model)])
    for argv in (INSPECT, DEFORM):
        _check(ws, capsys, argv, 5, "package checksum mismatch", monkeypatch.chdir)


def test_manifest_with_duplicate_keys(ws, capsys, monkeypatch):
    manifest, model = _rig_parts(ws)
    text = json.dumps(_sealed(manifest, model))
    text = text[:-1] + ', "defaults": {"temperature": 50.0, "mode": "affine"}}'
    _write(ws / "bad.rig", [("rig.json", text), ("model.onnx", model)])
    _check(ws, capsys, INSPECT, 5, "duplicate key 'defaults'", monkeypatch.chdir)


def test_version_2_without_package_digest(ws, capsys, monkeypatch):
    manifest, model = _rig_parts(ws)
    manifest.pop("package_sha256")
    _write(ws / "bad.rig", [("rig.json", json.dumps(manifest)), ("model.onnx", model)])
    _check(ws, capsys, INSPECT, 5, "has no package_sha256", monkeypatch.chdir)


def _digest(ws, capsys, rig="t.rig"):
    assert main(["inspect", str(ws / rig)]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "rig sha256" in ln)
    return line.split()[2]


def test_expect_sha256(ws, capsys, monkeypatch):
    digest = _digest(ws, capsys)
    manifest, model = _rig_parts(ws)
    assert digest == manifest["package_sha256"] == package_digest(manifest, model)
    file_sha = hashlib.sha256((ws / "t.rig").read_bytes()).hexdigest()
    monkeypatch.chdir(ws)
    for good in (digest, digest.upper(), file_sha):
        assert main(["deform", "t.rig", "teapot.obj", "-d", D, "-o", f"ok_{good[:4]}.obj", "-q",
                     "--expect-sha256", good]) == 0
    # the author's own (recomputed) checksums are consistent, but not what the user trusts
    manifest["control_points"]["positions"][0][1] += 0.05
    _write(ws / "bad.rig", [("rig.json", json.dumps(_sealed(manifest, model))),
                            ("model.onnx", model)])
    assert main(["inspect", "bad.rig"]) == 0
    capsys.readouterr()
    for argv in (INSPECT, DEFORM,
                 ["preview", "bad.rig", "teapot.obj", "-d", D, "-o", "p.png"],
                 ["quantize", "bad.rig", "-o", "q.rig"]):
        _check(ws, capsys, argv + ["--expect-sha256", digest], 5,
               f"does not match the expected {digest}", monkeypatch.chdir)
    _check(ws, capsys, DEFORM + ["--expect-sha256", "abc"], 2, "64 hexadecimal digits",
           monkeypatch.chdir)


def test_batch_rig_sha256(ws, capsys, monkeypatch):
    pytest.importorskip("distributed")
    yaml = pytest.importorskip("yaml")
    digest = _digest(ws, capsys)
    monkeypatch.chdir(ws)
    job = {"rig": "t.rig", "asset": "teapot.obj", "deformation": D}
    (ws / "jobs.yaml").write_text(yaml.safe_dump({"jobs": [
        {"deform": dict(job, output="good.obj", rig_sha256=digest)},
        {"deform": dict(job, output="bad.obj", rig_sha256="0" * 64)}]}))
    assert main(["batch", "jobs.yaml", "--workers", "1", "-q"]) == 1
    assert (ws / "good.obj").exists() and not (ws / "bad.obj").exists()
    report = [json.loads(ln) for ln in (ws / "jobs.report.jsonl").read_text().splitlines()]
    failed = [r for r in report if "job" in r and r.get("status") != "succeeded"]  # not the summary
    assert len(failed) == 1 and "does not match the expected" in json.dumps(failed[0])
    (ws / "jobs2.yaml").write_text(yaml.safe_dump({"jobs": [
        {"deform": dict(job, output="x.obj", rig_sha256="not-hex")}]}))
    _check(ws, capsys, ["batch", "jobs2.yaml", "--workers", "1"], 2,
           "rig_sha256: expected sha256 must be 64 hexadecimal digits", monkeypatch.chdir)


def test_version_1_rig_loads_with_a_warning(ws, capsys, monkeypatch):
    """Rigs written before the package digest: still load, once warned; the digest is computed."""
    manifest, model = _rig_parts(ws)
    manifest.pop("package_sha256")
    manifest["format_version"] = 1
    manifest["defaults"].pop("lock")  # format 1 knew no lock
    _write(ws / "v1.rig", [("rig.json", json.dumps(manifest)), ("model.onnx", model)])
    monkeypatch.chdir(ws)
    assert main(["deform", "v1.rig", "teapot.obj", "-d", D, "-o", "v1.obj", "-q",
                 "--expect-sha256", package_digest(manifest, model)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "rig format version 1: its checksum covers model.onnx only" in err[0]


# --------------------------------------------------------------------------- weight cache
def _deform_cached(ws, out, cache="cache"):
    return main(["deform", "t.rig", "teapot.obj", "-d", D, "-o", out, "--cache-dir", cache, "-q"])


@pytest.fixture
def cached(ws, capsys, monkeypatch):
    """ws with a reference output (no cache) and one written cache entry."""
    monkeypatch.chdir(ws)
    assert main(["deform", "t.rig", "teapot.obj", "-d", D, "-o", "ref.obj", "-q"]) == 0
    assert _deform_cached(ws, "first.obj") == 0
    assert (ws / "first.obj").read_text() == (ws / "ref.obj").read_text()
    (entry,) = (ws / "cache").glob("*.npy")
    capsys.readouterr()
    return entry


def _forge(entry, arr=None, meta=None, raw=None):
    """Rewrite a cache entry as a stray writer would, recomputing its data sha256."""
    if raw is None:
        with open(entry, "wb") as fh:
            np.save(fh, arr)
        raw = entry.read_bytes()
    else:
        entry.write_bytes(raw)
    meta_path = entry.with_suffix(".json")
    m = json.loads(meta_path.read_text()) if meta is None else meta
    offset = 10 + struct.unpack_from("<H", raw, 8)[0]  # .npy 1.0: magic, version, header
    m["data_sha256"] = hashlib.sha256(raw[offset:]).hexdigest()
    meta_path.write_text(json.dumps(m))


def _swap_columns(entry):
    arr = np.load(entry)
    _forge(entry, arr[:, [1, 0, *range(2, arr.shape[1])]].copy())


def _nan(entry):
    arr = np.load(entry).copy()
    arr[5, 2] = np.nan
    _forge(entry, arr)


def _too_few_rows(entry):
    arr = np.load(entry)[:-10].copy()
    meta = json.loads(entry.with_suffix(".json").read_text())
    meta["shape"] = list(arr.shape)
    _forge(entry, arr, meta)


def _header_1e10_rows(entry):
    raw = entry.read_bytes()
    header_len = struct.unpack_from("<H", raw, 8)[0]
    header = raw[10:10 + header_len].decode("latin1")
    shape = header[header.index("(") : header.index(")") + 1]
    forged = header.replace(shape, "(10000000000, 8)").rstrip().ljust(header_len - 1) + "\n"
    _forge(entry, raw=raw[:10] + forged.encode("latin1") + raw[10 + header_len:])


def _meta_list(entry):
    entry.with_suffix(".json").write_text("[1, 2, 3]")


def _truncated(entry):
    raw = entry.read_bytes()
    _forge(entry, raw=raw[: len(raw) - 1000])


def _other_points(entry):
    """the right rows in another order (as another asset's entry would be): consistent metadata."""
    arr = np.load(entry)
    _forge(entry, arr[np.random.default_rng(3).permutation(len(arr))].copy())


CACHE_FORGERIES = {
    "swapped-columns": (_swap_columns, "recomputed rows differ"),
    "rows-of-another-order": (_other_points, "recomputed rows differ"),
    "nan-logit": (_nan, "NaN or infinite logits"),
    "too-few-rows": (_too_few_rows, "metadata's shape"),
    "header-declares-1e10-rows": (_header_1e10_rows, "header declares"),
    "metadata-is-a-list": (_meta_list, "metadata is a JSON list"),
    "truncated-data": (_truncated, "data bytes for a"),
}


@pytest.mark.parametrize("name", sorted(CACHE_FORGERIES))
def test_forged_cache_entry_is_recomputed(ws, cached, capsys, name):
    forge, text = CACHE_FORGERIES[name]
    forge(cached)
    inputs = {p: tree_hashes(ws)[p] for p in ("t.rig", "teapot.obj", "cp.json")}
    assert _deform_cached(ws, "again.obj") == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "warning: weight cache entry" in err[0] and text in err[0], err
    assert "recomputing" in err[0]
    assert (ws / "again.obj").read_text() == (ws / "ref.obj").read_text()
    assert {p: tree_hashes(ws)[p] for p in inputs} == inputs
    assert _deform_cached(ws, "third.obj") == 0  # the entry was rewritten: a clean hit now
    assert capsys.readouterr().err == ""


def test_cache_dir_naming_a_file(ws, capsys, monkeypatch):
    monkeypatch.chdir(ws)
    (ws / "cachefile").write_text("not a folder")
    assert _deform_cached(ws, "o.obj", cache="cachefile") == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "cannot write the weight cache in cachefile" in err[0]
    assert (ws / "cachefile").read_text() == "not a folder" and (ws / "o.obj").exists()


@pytest.mark.parametrize("failure", ["read-only", "disk-full"])
def test_cache_write_failure_does_not_abandon_the_deformation(ws, capsys, monkeypatch, failure):
    import neuralmls.runtime.atomic_io as atomic_io
    import neuralmls.runtime.weight_cache as wc
    monkeypatch.chdir(ws)
    real_open = open

    if failure == "read-only":
        def refusing(real):
            def create(path, *args, **kw):
                if "cache" in str(path):
                    raise OSError(errno.EROFS, "Read-only file system")
                return real(path, *args, **kw)
            return create
        for name in ("_mkdir_private", "_open_unnamed"):  # every way atomic_io creates files
            monkeypatch.setattr(atomic_io, name, refusing(getattr(atomic_io, name)))
        reason = "Read-only file system"
    else:  # writes under the cache folder land on /dev/full: the kernel's ENOSPC
        def full_open(path, mode="r", *args, **kw):
            if "cache" in str(path) and "w" in mode:
                return real_open("/dev/full", mode, *args, **kw)
            return real_open(path, mode, *args, **kw)
        monkeypatch.setattr(wc, "open", full_open, raising=False)
        reason = "No space left on device"
    assert _deform_cached(ws, "o.obj") == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "cannot write the weight cache" in err[0] and reason in err[0], err
    assert (ws / "o.obj").exists()
    assert not [p for p in (ws / "cache").glob("*") if p.suffix == ".npy" or ".tmp" in p.name]


def test_case_count(capsys):
    total = len(GRAPHS) + len(ZIPS) + len(CACHE_FORGERIES) + 14  # + the single cases above
    with capsys.disabled():
        print(f"\nrobustness (rigs and caches): {total} hostile inputs")
    assert total >= 45
