"""Untrusted inputs that used to overwrite inputs, hang, exhaust memory or crash: aliased
outputs, killed writes, resource bombs in manifests and deformation files, out-of-range
numbers, broken USD/PLY topology, unwritable layers, over-long paths.

Each case ends in its documented exit code with one line, nothing written, the inputs
untouched (the same ``_check`` as ``test_hostile_inputs``). Cases that would block or
exhaust memory on a broken reader run in a subprocess with a timeout and an address-space
limit, so a regression fails instead of hanging or taking the machine down.
"""

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import test_hostile_inputs as hostile
from neuralmls.cli import build_parser

from conftest import ROOT, tree_hashes
from test_hostile_inputs import D, _check

ws = hostile.ws  # the same workspace fixture: teapot.obj, cp.json, t.rig

LONG = "x" * 300  # one path component longer than NAME_MAX


def _usda(body):
    return f'#usda 1.0\ndef Mesh "m" {{\n {body}\n}}\n'


TRI = " point3f[] points = [(0, 0.1, 0), (0.1, 0.1, 0), (0, 0.2, 0)]"


def _ply(header_vertices, rows, faces=(), binary=False):
    head = ["ply", "format ascii 1.0", f"element vertex {header_vertices}",
            "property float x", "property float y", "property float z"]
    if faces:
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    body = "".join(f"{x} {y} {z}\n" for x, y, z in rows)
    body += "".join(f"{len(f)} {' '.join(map(str, f))}\n" for f in faces)
    return "\n".join(head + ["end_header"]) + "\n" + body


def _binary_ply(header_vertices, n):
    head = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {header_vertices}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n").encode()
    return head + np.zeros((n, 3), np.float32).tobytes()


PLY_ROWS = [(0, 0.1, 0), (0.1, 0.1, 0), (0, 0.2, 0)]


def _deform(asset="teapot.obj", deformation=D, out="out.obj", *extra):
    return ["deform", "t.rig", asset, "-d", deformation, "-o", out, *extra]


def _symlink(name, target):
    def make(ws):
        os.symlink(target, ws / name)
    return make


def _hardlink(name, target):
    def make(ws):
        os.link(ws / target, ws / name)
    return make


def _json_copy(name):
    def make(ws):
        (ws / name).parent.mkdir(parents=True, exist_ok=True)
        (ws / name).write_bytes((ws / "cp.json").read_bytes())
    return make


def _cp(data):
    def make(ws):
        (ws / "c.json").write_text(json.dumps(data))
    return make


def _write(name, content):
    def make(ws):
        path = ws / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return make


def _offsets(value):
    return _write("d.json", json.dumps({"offsets": {"base": value}}))


CASES = [
    # ---- outputs that name an input, however spelled
    ("deform-output-is-deformation-file", _json_copy("moves.obj"),
     _deform(deformation="moves.obj:long_spout", out="moves.obj"), 6, "overwrite the input"),
    ("deform-output-symlink-to-deformation", _symlink("alias.obj", "cp.json"),
     _deform(out="alias.obj"), 6, "overwrite the input"),
    ("deform-output-hardlink-to-deformation", _hardlink("cp_link.obj", "cp.json"),
     _deform(out="cp_link.obj"), 6, "overwrite the input"),
    ("deform-output-dotdot-to-deformation", _json_copy("sub/moves.obj"),
     _deform(deformation="sub/moves.obj:long_spout", out="sub/../sub/moves.obj"), 6,
     "overwrite the input"),
    ("deform-force-still-protects-rig", _hardlink("r.obj", "t.rig"),
     _deform(out="r.obj", deformation=D) + ["--force"], 6, "overwrite the input"),
    ("preview-output-is-deformation-file", _json_copy("d.png"),
     ["preview", "t.rig", "teapot.obj", "-d", "d.png:long_spout", "-o", "d.png"], 6,
     "overwrite the input"),
    ("evaluate-output-is-control-points", None,
     ["evaluate", "teapot.obj", "-c", "cp.json", "-o", "cp.json"], 6, "overwrite the input"),
    ("batch-report-is-manifest", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "o.obj"}}]})),
     ["batch", "m.json", "--report", "m.json"], 6, "overwrite the input"),
    ("batch-report-is-a-jobs-rig", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "o.obj"}}]})),
     ["batch", "m.json", "--report", "t.rig"], 6, "overwrite the input"),
    ("batch-report-is-a-deformation-file", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "o.obj"}}]})),
     ["batch", "m.json", "--report", "./cp.json"], 6, "overwrite the input"),
    ("batch-job-writes-its-own-asset", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "teapot.obj"}}]})),
     ["batch", "m.json"], 2, "would overwrite"),
    ("batch-job-writes-its-own-control-points", _write("m.json", json.dumps({"jobs": [
        {"train": {"asset": "teapot.obj", "control_points": "cp.json", "output": "cp.json"}}]})),
     ["batch", "m.json"], 2, "would overwrite"),
    ("batch-job-writes-another-jobs-deformation", lambda ws: (
        _json_copy("d.json")(ws), _write("m.json", json.dumps({"jobs": [
            {"deform": {"rig": "t.rig", "asset": "teapot.obj", "deformation": "d.json:long_spout",
                        "output": "o.obj"}},
            {"train": {"asset": "teapot.obj", "control_points": "cp.json",
                       "output": "d.json"}}]}))(ws)),
     ["batch", "m.json"], 2, "would overwrite"),
    # ---- paths the OS cannot represent (NAME_MAX)
    ("deform-output-name-too-long", None, _deform(out=LONG + ".obj"), 6, "file name of"),
    ("deform-asset-name-too-long", None, _deform(asset=LONG + ".obj"), 2, "file name of"),
    ("deform-deformation-name-too-long", None, _deform(deformation=LONG + ".json:x"), 2,
     "file name of"),
    ("train-output-name-too-long", None, ["train", "teapot.obj", "-c", "cp.json", "-o",
                                          LONG + ".rig"], 6, "file name of"),
    ("preview-output-name-too-long", None, ["preview", "t.rig", "teapot.obj", "-d", D, "-o",
                                            LONG + ".png"], 6, "file name of"),
    ("evaluate-output-name-too-long", None, ["evaluate", "teapot.obj", "-c", "cp.json", "-o",
                                             LONG + ".md"], 6, "file name of"),
    ("inspect-rig-name-too-long", None, ["inspect", LONG + ".rig"], 2, "file name of"),
    ("batch-report-name-too-long", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "o.obj"}}]})),
     ["batch", "m.json", "--report", LONG + ".jsonl"], 6, "file name of"),
    ("batch-job-output-name-too-long", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": LONG + ".obj"}}]})),
     ["batch", "m.json"], 2, "file name of"),
    # ---- numbers out of their documented range
    ("temperature-underflows-float32", None, _deform() + ["-t", "1e-40"], 2,
     "must be a number in [1e-06, 1e+06]"),
    ("temperature-too-high", None, _deform() + ["-t", "1e7"], 2, "must be a number in"),
    ("preview-temperature-strip-out-of-range", None,
     ["preview", "t.rig", "teapot.obj", "-d", D, "--temperatures", "1,1e-30", "-o", "p.png"], 2,
     "must be a number in"),
    ("train-fourier-frequencies-huge", None, ["train", "teapot.obj", "-c", "cp.json", "-o",
                                              "n.rig", "--fourier-frequencies", "100000000"], 2,
     "--fourier-frequencies must be a whole number in [0, 4096]"),
    ("train-steps-huge", None, ["train", "teapot.obj", "-c", "cp.json", "-o", "n.rig", "--steps",
                                "10000000000"], 2, "--steps must be a whole number in"),
    ("train-sigma-infinite", None, ["train", "teapot.obj", "-c", "cp.json", "-o", "n.rig",
                                    "--fourier-sigma", "inf"], 2, "--fourier-sigma must be"),
    ("batch-workers-zero", _write("m.json", "{}"), ["batch", "m.json", "--workers", "0"], 2,
     "must be between 1 and"),
    ("batch-workers-negative", _write("m.json", "{}"), ["batch", "m.json", "--workers", "-1"], 2,
     "must be between 1 and"),
    ("batch-fourier-frequencies-huge", _write("m.json", json.dumps({"jobs": [{"train": {
        "asset": "teapot.obj", "control_points": "cp.json", "output": "n.rig",
        "fourier_frequencies": 100000000}}]})), ["batch", "m.json"], 2,
     "--fourier-frequencies must be a whole number in"),
    ("batch-steps-not-a-number", _write("m.json", json.dumps({"jobs": [{"train": {
        "asset": "teapot.obj", "control_points": "cp.json", "output": "n.rig",
        "steps": "many"}}]})), ["batch", "m.json"], 2, "--steps must be a whole number"),
    ("batch-temperature-underflows", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "temperature": 1e-40,
        "output": "o.obj"}}]})), ["batch", "m.json"], 2, "must be a number in"),
    # ---- deformation / control-point values
    ("offset-1e300", _offsets([0, 1e300, 0]), _deform(deformation="d.json"), 4, "out of range"),
    ("offset-sum-out-of-range", _write("d.json", json.dumps(
        {"targets": {"base": [9e14, 0, 0]}, "offsets": {"lid_knob": [0, 1e15, 0]}})),
     _deform(deformation="d.json"), 4, "out of range"),
    ("target-1e20", _write("d.json", json.dumps({"targets": {"base": [0, 1e20, 0]}})),
     _deform(deformation="d.json"), 4, "out of range"),
    ("control-point-at-1e20", _cp({"control_points": [
        {"name": "a", "position": [0, 0, 0]}, {"name": "b", "position": [1e20, 0, 0]}]}),
     ["train", "teapot.obj", "-c", "c.json", "-o", "n.rig"], 4, "out of range"),
    ("coincident-with-a-point-sorting-between", _cp({"control_points": [
        {"name": "a", "position": [0.1, 0.2, 0.3]}, {"name": "c", "position": [0.1, 0.5, 0.0]},
        {"name": "b", "position": [0.1 + 1e-13, 0.2, 0.3]}]}),
     ["train", "teapot.obj", "-c", "c.json", "-o", "n.rig", "--steps", "5"], 4,
     "'a' and 'b' are at the same position"),
    ("unknown-names-listed-boundedly", _write("d.json", json.dumps(
        {"offsets": {f"nobody_{i}": [0, 0, 0] for i in range(80_000)}})),
     _deform(deformation="d.json"), 4, "and 79950 more"),
    ("deformation-file-over-64mb", lambda ws: os.truncate(_touch(ws / "d.json"), 65 * 2**20),
     _deform(deformation="d.json"), 4, "at most 64 MiB"),
    # ---- batch resource bombs
    ("batch-yaml-alias", _write("m.yaml", textwrap.dedent("""\
        lol: &a [x, x, x, x, x, x, x, x, x]
        lol2: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]
        jobs:
          - explode: {asset: teapot.obj}
        """)), ["batch", "m.yaml"], 2, "anchors and aliases are not supported"),
    ("batch-yaml-anchor-on-a-job", _write("m.yaml", textwrap.dedent("""\
        jobs:
          - &j {explode: {asset: teapot.obj}}
        """)), ["batch", "m.yaml"], 2, "anchors and aliases are not supported"),
    ("batch-manifest-over-size-cap", lambda ws: os.truncate(_touch(ws / "m.json"), 9 * 2**20),
     ["batch", "m.json"], 2, "at most 8 MiB"),
    ("batch-expansion-bomb", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "output": "o{index}.obj",
        "temperature": [1.0] * 60, "flatten": [False] * 60, "animate": [False] * 60,
        "instancing": ["transform"] * 60, "mode": ["rigid", "bogus"] + ["rigid"] * 58}}]})),
     ["batch", "m.json"], 2, "expands to 777,600,000 jobs"),
    ("batch-placeholder-huge-width", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D,
        "output": "{index:>300}.obj"}}]})), ["batch", "m.json"], 2, "bad placeholder"),
    ("batch-placeholder-attribute-access", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D,
        "output": "{asset.__class__.__mro__[1]}.obj"}}]})), ["batch", "m.json"], 2,
     "bad placeholder"),
    ("batch-placeholder-index-access", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D,
        "output": "{asset[0]}.obj"}}]})), ["batch", "m.json"], 2, "bad placeholder"),
    ("batch-placeholder-conversion", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D,
        "output": "{asset!r}.obj"}}]})), ["batch", "m.json"], 2, "bad placeholder"),
    ("batch-placeholder-nested-spec", _write("m.json", json.dumps({"jobs": [{"deform": {
        "rig": "t.rig", "asset": "teapot.obj", "deformation": D,
        "output": "{index:{index}}.obj"}}]})), ["batch", "m.json"], 2, "bad placeholder"),
    # ---- USD topology and magnitudes
    ("usd-face-index-beyond-points", _write("m.usda", _usda(
        "int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0, 1, 9]\n" + TRI
        + '\n normal3f[] normals = [(0,0,1),(0,0,1),(0,0,1)] (interpolation = "faceVarying")')),
     _deform(asset="m.usda", out="o.usda"), 3, "refers to point 9"),
    ("usd-negative-face-index", _write("m.usda", _usda(
        "int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0, 1, -1]\n" + TRI)),
     _deform(asset="m.usda", out="o.usda"), 3, "refers to point -1"),
    ("usd-uniform-normal-without-indices", _write("m.usda", _usda(
        "int[] faceVertexCounts = [3]\n" + TRI
        + '\n normal3f[] normals = [(0,0,1)] (interpolation = "uniform")')),
     _deform(asset="m.usda", out="o.usda"), 3, "faceVertexCounts sum to 3"),
    ("usd-negative-face-count", _write("m.usda", _usda(
        "int[] faceVertexCounts = [-3, 6]\n int[] faceVertexIndices = [0, 1, 2]\n" + TRI)),
     _deform(asset="m.usda", out="o.usda"), 3, "negative count"),
    ("usd-points-1e30", _write("m.usda", _usda(" point3f[] points = [(0, 0, 0), (1e30, 0, 0)]")),
     _deform(asset="m.usda", out="o.usda"), 3, "out of range"),
    ("usd-points-3e38", _write("m.usda", _usda(" point3f[] points = [(0, 0, 0), (3e38, 0, 0)]")),
     _deform(asset="m.usda", out="o.usda"), 3, "out of range"),
    ("usd-transform-scales-out-of-range", _write("m.usda", textwrap.dedent("""\
        #usda 1.0
        def Xform "x" {
            double3 xformOp:scale = (1e20, 1e20, 1e20)
            uniform token[] xformOpOrder = ["xformOp:scale"]
            def Points "p" {
                point3f[] points = [(0, 0.1, 0), (0.1, 0.1, 0)]
            }
        }
        """)), _deform(asset="m.usda", out="o.usda"), 3, "out of range"),
    ("usd-output-is-a-referenced-layer", lambda ws: (
        (ws / "geo.usda").write_text(_usda(TRI)),
        (ws / "top.usda").write_text('#usda 1.0\ndef "w" (prepend references = @./geo.usda@) {}\n')),
     _deform(asset="top.usda", out="geo.usda"), 6, "overwrite the input"),
    # ---- PLY
    ("ply-face-missing-vertex", _write("b.ply", _ply(3, PLY_ROWS, faces=[(0, 1, 7)])),
     _deform(asset="b.ply", out="o.ply"), 3, "refers to vertex 7"),
    ("ply-face-negative-vertex", _write("b.ply", _ply(3, PLY_ROWS, faces=[(0, 1, -2)])),
     _deform(asset="b.ply", out="o.ply"), 3, "refers to vertex -2"),
    ("ply-header-1e9-vertices-ascii", _write("b.ply", _ply(10**9, PLY_ROWS * 4)),
     _deform(asset="b.ply", out="o.ply"), 3, "declares vertex: 1,000,000,000"),
    ("ply-header-1e9-vertices-binary", _write("b.ply", _binary_ply(10**9, 10)),
     _deform(asset="b.ply", out="o.ply"), 3, "declares vertex: 1,000,000,000"),
    ("ply-header-no-end", _write("b.ply", "ply\nformat ascii 1.0\nelement vertex 3\n"),
     _deform(asset="b.ply", out="o.ply"), 3, "no 'end_header'"),
]


def _touch(path):
    path.write_bytes(b"")
    return path


def _materialise(ws, make):
    if make is not None:
        make(ws)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_untrusted_input(ws, capsys, monkeypatch, case):
    _, make, argv, code, text = case
    _materialise(ws, make)
    _check(ws, capsys, argv, code, text, monkeypatch.chdir)


# --------------------------------------------------------------------------- subprocess cases
def _limited_run(argv, cwd, timeout=120, memory=6 * 2**30, fsize=None):
    """Run the CLI in a child with an address-space limit (and optionally a file-size
    limit with SIGXFSZ ignored, which is how a full disk looks to a writer)."""
    def limits():
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
        if fsize is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "neuralmls.cli", *argv], cwd=cwd,
                          preexec_fn=limits, capture_output=True, text=True, timeout=timeout,
                          env=env)


def _one_error_line(proc, code, text):
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()
             and not ln.startswith("neuralmls: warning")]
    assert proc.returncode == code, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("neuralmls: error") and text in lines[0], \
        proc.stderr[-2000:]


def _fifo(ws, name):
    os.mkfifo(ws / name)
    return name


SUBPROCESS_CASES = [
    # (id, setup(ws) -> None, argv, code, text)
    ("deformation-file-is-a-fifo", lambda ws: _fifo(ws, "d.json"),
     _deform(deformation="d.json"), 4, "is a FIFO"),
    ("deformation-file-is-dev-zero", None, _deform(deformation="/dev/zero"), 4,
     "is a character device"),
    ("control-points-are-dev-zero", None,
     ["train", "teapot.obj", "-c", "/dev/zero", "-o", "n.rig"], 4, "is a character device"),
    ("asset-is-a-fifo", lambda ws: _fifo(ws, "f.obj"), _deform(asset="f.obj"), 3, "is a FIFO"),
    ("usd-stage-is-a-fifo", lambda ws: _fifo(ws, "f.usda"), _deform(asset="f.usda", out="o.usda"),
     3, "is a FIFO"),
    ("manifest-is-a-fifo", lambda ws: _fifo(ws, "m.yaml"), ["batch", "m.yaml"], 2, "is a FIFO"),
    ("eighty-thousand-deformation-names", lambda ws: (ws / "d.json").write_text(json.dumps(
        {"deformations": [{"name": f"d{i}", "offsets": {}} for i in range(80_000)]
         + [{"name": "d7", "offsets": {}}]})), _deform(deformation="d.json:d1"), 4,
     "duplicate deformation name(s) 'd7'"),
    ("evaluate-ply-faces-missing-vertices", lambda ws: (ws / "b.ply").write_text(
        _ply(3, PLY_ROWS, faces=[(0, 1, 2), (0, 2, 40)])),
     ["evaluate", "b.ply", "-c", "cp.json", "--rig", "t.rig"], 3, "refers to vertex 40"),
]


@pytest.mark.parametrize("case", SUBPROCESS_CASES, ids=[c[0] for c in SUBPROCESS_CASES])
def test_untrusted_input_in_a_child(ws, case):
    _, setup, argv, code, text = case
    if setup is not None:
        setup(ws)
    before = tree_hashes(ws)
    proc = _limited_run(argv, ws)
    _one_error_line(proc, code, text)
    assert tree_hashes(ws) == before


@pytest.mark.parametrize("out", ["o.usda", "o.usdc"])
def test_full_disk_while_writing(ws, out):
    """A write that fails half-way (file size limit, as on a full disk): exit 6, one line,
    no output and no temporary left."""
    from pxr import Usd, UsdGeom

    from neuralmls.runtime.formats.obj.document import parse_obj
    stage = Usd.Stage.CreateNew(str(ws / "tp.usda"))
    UsdGeom.Points.Define(stage, "/tp").GetPointsAttr().Set(
        parse_obj(ws / "teapot.obj").positions.astype(np.float32).tolist())
    stage.GetRootLayer().Save()
    asset = "tp.usda"
    before = tree_hashes(ws)
    proc = _limited_run(_deform(asset=asset, out=out), ws, fsize=4096)
    _one_error_line(proc, 6, "cannot write")
    assert tree_hashes(ws) == before
    assert not [p for p in os.listdir(ws) if ".tmp" in p]


# --------------------------------------------------------------------------- killed writers
KILLED_WRITER = """
import os, signal, sys
from pathlib import Path
import neuralmls.runtime.atomic_io as aio
target = Path(sys.argv[1])
if sys.argv[2] == "path":
    with aio.atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        os.kill(os.getpid(), signal.SIGKILL)
else:
    real = aio._write_all
    def dying(fd, data):
        os.write(fd, data[:4])
        os.kill(os.getpid(), signal.SIGKILL)
    aio._write_all = dying
    aio.atomic_write_bytes(target, b"complete content")
"""


def _temporaries(folder):
    return sorted(p for p in os.listdir(folder) if ".tmp" in p)


@pytest.mark.parametrize("how", ["path", "bytes"])
def test_sigkilled_write_leaves_nothing_for_good(tmp_path, how):
    """A writer killed with SIGKILL: the output is untouched, and no temporary survives
    the next write into the folder (an unnamed O_TMPFILE never has one; a named one is
    swept once its process is gone)."""
    from neuralmls.runtime.atomic_io import atomic_write_bytes
    target = tmp_path / "out.obj"
    target.write_bytes(b"old")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(target), how], env=env,
                          timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert target.read_bytes() == b"old"
    atomic_write_bytes(tmp_path / "other.obj", b"x")  # any later write into the folder
    assert _temporaries(tmp_path) == []


def test_sigterm_during_a_write_removes_the_temporary(ws):
    """SIGTERM mid-write ends the CLI with 128 + 15 after removing its temporary."""
    script = textwrap.dedent("""
        import contextlib, os, signal, sys, time
        import neuralmls.runtime.formats.obj.format as assets
        from neuralmls.cli import main
        real = assets.atomic_path
        @contextlib.contextmanager
        def dying(path):
            with real(path) as tmp:
                tmp.write_bytes(b"partial")
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(30)
                yield tmp
        assets.atomic_path = dying
        sys.exit(main(sys.argv[1:]))
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", script, *_deform()], cwd=ws, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr[-2000:]
    assert "terminated by signal 15" in proc.stderr
    assert _temporaries(ws) == [] and not (ws / "out.obj").exists()


# --------------------------------------------------------------------------- units
def test_long_dependency_chain_validates(ws):
    """1,500 deform jobs, each reading the previous one's output, listed last first (so a
    recursive walk goes 1,500 deep): no RecursionError."""
    from neuralmls.manifest import load_jobs
    jobs = [{"deform": {"rig": "t.rig", "asset": "teapot.obj" if i == 0 else f"c/{i - 1}.obj",
                        "deformation": D, "output": f"c/{i}.obj"}} for i in reversed(range(1500))]
    (ws / "chain.json").write_text(json.dumps({"jobs": jobs}))
    loaded = load_jobs(ws / "chain.json")
    assert len(loaded) == 1500 and all(len(j.needs) == 1 for j in loaded[:-1])


def test_long_dependency_cycle_is_named(ws):
    from neuralmls.manifest import ManifestError, load_jobs
    jobs = [{"deform": {"rig": "t.rig", "asset": f"c/{(i - 1) % 1200}.obj",
                        "deformation": D, "output": f"c/{i}.obj"}} for i in range(1200)]
    (ws / "cycle.json").write_text(json.dumps({"jobs": jobs}))
    with pytest.raises(ManifestError, match=r"dependency cycle jobs\[0\] -> .* more\)"):
        load_jobs(ws / "cycle.json")


def test_placeholders_are_plain_names_with_short_numeric_formats(ws):
    from neuralmls.manifest import ManifestError, load_jobs

    def outputs(template):
        (ws / "m.json").write_text(json.dumps({"jobs": [{"deform": {
            "rig": "t.rig", "asset": "teapot.obj", "deformation": D, "temperature": [0.5, 2],
            "output": template}}]}))
        return sorted(Path(j.output).name for j in load_jobs(ws / "m.json"))

    assert outputs("o_{index:03d}_{temperature:.2f}_{deformation}.obj") == [
        "o_000_0.50_long_spout.obj", "o_001_2.00_long_spout.obj"]
    for bad in ("{asset.__class__}_{index}.obj", "{index:<99999}.obj", "{index:x<9}.obj"):
        with pytest.raises(ManifestError, match="bad placeholder"):
            outputs(bad)


def test_run_batch_refuses_bad_worker_counts(ws):
    from neuralmls.batch import run_batch
    from neuralmls.runtime.errors import UsageError
    for bad in (-1, 0, 10**6, True):
        with pytest.raises(UsageError, match="workers must be"):
            run_batch(ws / "never-read.json", workers=bad)


def test_workers_argument_is_validated():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["batch", "m.yaml", "--workers", "-1"])


def test_far_point_does_not_make_near_points_coincident():
    """A control point at 1e14 (within range) must not widen the tolerance for the others:
    points 0.15 apart are distinct."""
    from neuralmls.runtime.control_points import parse_control_points
    cpf = parse_control_points({"control_points": [
        {"name": "a", "position": [0, 0, 0]}, {"name": "b", "position": [0.15, 0, 0]},
        {"name": "far", "position": [1e14, 0, 0]}]})
    assert cpf.names == ["a", "b", "far"]


def test_coincidence_is_exact_all_pairs():
    from neuralmls.runtime.control_points import coincident_pair
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1, 1, size=(1024, 3))
    assert coincident_pair(pts) is None
    pts[700] = pts[3] + [1e-12, -1e-12, 0]
    assert coincident_pair(pts) == (3, 700)


def test_temperature_range_is_one_definition():
    from neuralmls.runtime import Rig  # noqa: F401  (the range is the runtime's)
    from neuralmls.runtime.rig import TEMPERATURE_RANGE, check_temperature
    lo, hi = TEMPERATURE_RANGE
    assert check_temperature(lo) == lo and check_temperature(hi) == hi
    for bad in (lo / 2, hi * 2, True, float("nan")):
        with pytest.raises(ValueError):
            check_temperature(bad)


def test_extreme_temperatures_in_range_give_finite_weights(teapot_rig, teapot_paths):
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats.obj.document import parse_obj
    from neuralmls.runtime.rig import TEMPERATURE_RANGE
    pts = parse_obj(teapot_paths[0]).positions
    for engine in ("onnxruntime", "piecewise"):
        rig = Rig.load(teapot_rig, cache=None, engine=engine)
        for t in TEMPERATURE_RANGE:
            w = rig.weights(pts, temperature=t)
            assert np.isfinite(w).all()
            np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-4)


def test_train_config_bounds():
    pytest.importorskip("torch")
    from neuralmls.runtime.errors import UsageError
    from neuralmls.service import check_train_config
    from neuralmls.training import ConfigError, TrainConfig
    TrainConfig().validate()
    for bad in ({"max_steps": 10**10}, {"fourier_frequencies": 10**8}, {"lr": float("nan")},
                {"max_steps": "100"}, {"seed": -1}, {"target_confidence": 1.0},
                {"fourier_sigma": 0.0}):
        with pytest.raises(ConfigError):
            TrainConfig(**bad).validate()
        with pytest.raises(UsageError):  # what the CLI and manifests see (exit 2)
            check_train_config(TrainConfig(**bad))


def test_case_count(capsys):
    """The README's count: every hostile input the robustness suite feeds (this file and
    test_hostile_inputs)."""
    earlier = len(hostile.CASES) + len(hostile.RIG_CASES) + 1 + 2 + len(hostile.BATCH)
    here = (len(CASES) + len(SUBPROCESS_CASES)
            + 2  # full disk: usda, usdc
            + 2 + 1  # SIGKILL (path and bytes writers), SIGTERM
            + 2 + 1 + 3  # 1,500-job chain, 1,200-job cycle, far control point, placeholders
            + 4 + 1  # worker counts through the API and the parser
            + 4 + 7)  # temperatures, train settings
    with capsys.disabled():
        print(f"\nrobustness: {earlier} + {here} = {earlier + here} hostile inputs")
    assert here >= 90


@pytest.mark.parametrize("name", [b"a\rb", b"tab\there", b"bad\xffbyte", b"bell\x07"])
def test_a_path_with_control_characters_is_named_in_one_line(tmp_path, capsys, name):
    """A path holding a CR, a tab, a byte that is not UTF-8 or another control character is
    named with escapes: the message stays one printable line (a CR would have overwritten
    the start of it in a terminal)."""
    from neuralmls.cli import main
    missing = os.fsdecode(os.path.join(os.fsencode(tmp_path), name + b".rig"))
    code = main(["deform", missing, str(tmp_path / "a.obj"), "-o", str(tmp_path / "out.obj"),
                 "--deformation", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert code != 0
    line = err.strip()
    assert err.count("\n") == 1 and line.isprintable(), err
    assert ascii(name)[2:-1].replace("\\xff", "\\udcff") in line, line  # named, escaped
    assert not (tmp_path / "out.obj").exists()
