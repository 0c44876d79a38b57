"""Build the fuzz seeds and fixtures (into fuzz/work/, ignored by git) at run time.

    python fuzz/corpus.py [--rig PATH] [--quick]

- fixtures/teapot.rig: a small rig trained on the bundled teapot (needs torch; or
  ``--rig`` copies a rig already trained, as the pytest fixture does);
- corpus/<target>/: seeds from ../shared/data (the shapes' OBJ files, cut to a size the
  fuzzer mutates quickly, and PLY/.xyz/glTF written from them), from the hostile-input
  tests (tests/robustness/: every file their cases write, routed by its type) and from
  the fixture rig (its manifest with each field given a value of another type, the
  tampered zips of test_hostile_rigs, a valid weight-cache entry...).

Nothing large is copied into the repository; the folder is rebuilt on every run.
``--quick`` (the CI test): at most QUICK_SEEDS seeds per target, fewer sources.
"""

import argparse
import contextlib
import hashlib
import io
import json
import os
import shutil
import struct
import sys
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import targets  # noqa: E402

SHARED = Path(os.environ.get("NEURALMLS_SHARED_DATA", ROOT.parent / "shared" / "data"))
SEED_BYTES = 48 << 10  # larger shared files are cut to this (at a line end)
QUICK_SEEDS = 40  # seeds per target with --quick (each harness replays all of them first)


class Seeds:
    """corpus/<target>/<sha1> files, deduplicated, each at most the target's max_len."""

    def __init__(self, root, limit=None):
        self.root = Path(root)
        shutil.rmtree(self.root, ignore_errors=True)
        self.counts = {}
        self.limit = limit  # seeds per target at most (the first ones added)

    def add(self, target, data):
        if isinstance(data, str):
            data = data.encode()
        if self.limit is not None and self.counts.get(target, 0) >= self.limit:
            return
        data = bytes(data)[: targets.TARGETS[target].max_len]
        folder = self.root / target
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / hashlib.sha1(data).hexdigest()
        if not path.exists():
            path.write_bytes(data)
            self.counts[target] = self.counts.get(target, 0) + 1


def route(seeds, name, data):
    """Send a file written by a test case to the targets that read its kind."""
    suffix = Path(name).suffix.lower()
    if isinstance(data, str):
        data = data.encode()
    if suffix == ".obj":
        seeds.add("obj", data)
        seeds.add("diff_obj", data)
    elif suffix == ".ply":
        binary = b"format binary" in data[:200]
        seeds.add("ply_binary" if binary else "ply_ascii", data)
        if not binary:
            seeds.add("diff_ply_ascii", data)
    elif suffix == ".xyz":
        seeds.add("xyz", data)
        seeds.add("diff_xyz", data)
    elif suffix in (".glb", ".gltf"):
        seeds.add(suffix[1:], data)
    elif suffix == ".rig":
        seeds.add("rig", data)
        with contextlib.suppress(Exception):
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                seeds.add("rig_manifest", zf.read("rig.json"))
    elif suffix in (".yaml", ".yml"):
        seeds.add("batch", data)
    elif suffix == ".json":
        try:
            parsed = json.loads(data)
        except (ValueError, RecursionError):
            parsed = None
        if isinstance(parsed, dict) and "jobs" in parsed:
            seeds.add("batch", data)
        else:
            seeds.add("control_points", data)
            seeds.add("deformation", data)


# ------------------------------------------------------------------------ the fixture rig
def make_rig(dest, given=None):
    dest.parent.mkdir(parents=True, exist_ok=True)
    if given:
        shutil.copy(given, dest)
        return
    if dest.is_file():
        return
    from neuralmls.service import demo_paths, train_rig
    from neuralmls.training import TrainConfig
    obj, cp = demo_paths()[:2]
    tmp = dest.with_suffix(".tmp.rig")
    train_rig(obj, cp, tmp, TrainConfig(hidden=16, max_steps=10, samples=256, threads=1))
    os.replace(tmp, dest)


# ------------------------------------------------------------------- shared data seeds
def _cut(data, limit=SEED_BYTES):
    if len(data) <= limit:
        return data
    end = data.rfind(b"\n", 0, limit)
    return data[: end + 1 if end > 0 else limit]


def _ply_ascii(v, f, normals=None):
    head = ["ply", "format ascii 1.0", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z"]
    if normals is not None:
        head += ["property float nx", "property float ny", "property float nz"]
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    cols = v if normals is None else np.hstack([v, normals])
    rows = "".join(" ".join(f"{x:.6g}" for x in r) + "\n" for r in cols)
    faces = "".join(f"{len(t)} {' '.join(map(str, t))}\n" for t in f)
    return ("\n".join(head) + "\n" + rows + faces).encode()


def _ply_binary(v, f, order="<", float_type="float", index_type="int"):
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    ft = {"float": "f4", "double": "f8"}[float_type]
    it = {"int": "i4", "uint": "u4", "ushort": "u2"}[index_type]
    head = (f"ply\nformat {fmt} 1.0\ncomment fuzz seed\nelement vertex {len(v)}\n"
            f"property {float_type} x\nproperty {float_type} y\nproperty {float_type} z\n"
            f"element face {len(f)}\nproperty list uchar {index_type} vertex_indices\n"
            "end_header\n").encode()
    body = np.asarray(v, dtype=order + ft).tobytes()
    rec = np.dtype([("n", "u1"), ("i", order + it, (3,))])
    faces = np.zeros(len(f), rec)
    faces["n"] = 3
    faces["i"] = f
    return head + body + faces.tobytes()


def _xyz(v, normals=None):
    cols = v if normals is None else np.hstack([v, normals])
    return ("# fuzz seed\n" + "".join(" ".join(f"{x:.7g}" for x in r) + "\n"
                                      for r in cols)).encode()


def _vertex_normals(v, f):
    n = np.zeros_like(v)
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def shared_seeds(seeds):
    shapes = SHARED / "shapes"
    if not shapes.is_dir():
        print(f"corpus: {shapes} not found; no shared-data seeds", file=sys.stderr)
        return
    import trimesh
    for folder in sorted(p for p in shapes.iterdir() if p.is_dir()):
        obj = folder / "model.obj"
        raw = obj.read_bytes()
        route(seeds, "m.obj", _cut(raw))
        route(seeds, "m.obj", _cut(raw, 8 << 10))
        cp = (folder / "control_points.json").read_bytes()
        route(seeds, "cp.json", cp)
        mesh = trimesh.load(obj, force="mesh", process=False)
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        keep = min(len(v), 300)  # small pieces: fast inputs for the fuzzer
        sel = np.flatnonzero((f < keep).all(axis=1))[:400]
        sv, sf = v[:keep], f[sel]
        normals = _vertex_normals(sv, sf) if len(sf) else None
        route(seeds, "m.ply", _ply_ascii(sv, sf))
        if normals is not None:
            route(seeds, "m.ply", _ply_ascii(sv, sf, normals))
        for order, ft, it in (("<", "float", "int"), (">", "double", "uint"),
                              ("<", "double", "ushort")):
            route(seeds, "m.ply", _ply_binary(sv, sf, order, ft, it))
        route(seeds, "m.xyz", _xyz(sv))
        if normals is not None:
            route(seeds, "m.xyz", _xyz(sv, normals))
        small = trimesh.Trimesh(sv, sf, process=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            route(seeds, "m.glb", small.export(file_type="glb"))
            gltf = small.export(file_type="gltf", embed_buffers=True)
        route(seeds, "m.gltf", gltf["model.gltf"] if isinstance(gltf, dict) else gltf)


# --------------------------------------------------------------------- test-case seeds
def _workspace(tmp, rig):
    from neuralmls.service import demo_paths
    ws = Path(tempfile.mkdtemp(dir=tmp))
    obj, cp = demo_paths()[:2]
    shutil.copy(obj, ws / "teapot.obj")
    shutil.copy(cp, ws / "cp.json")
    shutil.copy(rig, ws / "t.rig")
    return ws


def _collect(seeds, ws, before):
    for p in sorted(ws.rglob("*")):
        if p.is_file() and not p.is_symlink() and p.stat().st_size <= (1 << 20):
            rel = str(p.relative_to(ws))
            data = p.read_bytes()
            if before.get(rel) != hashlib.sha1(data).hexdigest():
                route(seeds, p.name, data)


def _snapshot(ws):
    return {str(p.relative_to(ws)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in ws.rglob("*") if p.is_file()}


def _run_makers(seeds, tmp, rig, makers):
    for make in makers:
        ws = _workspace(tmp, rig)
        before = _snapshot(ws)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                make(ws)
        except Exception as exc:  # noqa: BLE001 - a maker needing a client we lack
            print(f"corpus: skipped a test case ({type(exc).__name__}: {exc})"[:200],
                  file=sys.stderr)
            continue
        _collect(seeds, ws, before)
        shutil.rmtree(ws, ignore_errors=True)


def test_seeds(seeds, tmp, rig, quick=False):
    sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "robustness")]
    import test_hostile_inputs as hostile
    import test_untrusted_inputs as untrusted

    makers = []
    for case in hostile.CASES:
        makers.append(lambda ws, files=case[1]: hostile._materialise(ws, files))
    for case in untrusted.CASES:
        if case[1] is not None:
            makers.append(case[1])
    ws = _workspace(tmp, rig)
    for files, _text in hostile._rig_cases(ws).values():
        if files is not None:
            makers.append(lambda w, files=files: hostile._materialise(w, files))
    for case in hostile.BATCH:
        makers.append(lambda w, jobs=case[1]: hostile._manifest_case(w, jobs))
    if not quick:
        import test_hostile_rigs as rigs
        for name, (build, _text) in rigs.ZIPS.items():
            if name != "file-over-the-size-limit":
                makers.append(build)
    _run_makers(seeds, tmp, rig, makers)
    for folder in (ROOT / "tests" / "data",):
        for p in folder.glob("*.json"):
            route(seeds, p.name, p.read_bytes())


# ----------------------------------------------------------------------- rig seeds
def manifest_seeds(seeds, rig_path, quick=False):
    from neuralmls.runtime.rig import Rig
    from neuralmls.runtime.rig_format import read_rig
    manifest, model = read_rig(rig_path)
    seeds.add("rig", rig_path.read_bytes())
    seeds.add("rig_manifest", json.dumps(manifest, indent=1))
    sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "robustness")]
    import test_manifest_fields as fields
    wrong = fields.WRONG if not quick else [None, "x", [1], {}]
    for path, _value in fields._paths(manifest):
        for value in wrong:
            seeds.add("rig_manifest", json.dumps(fields._set(manifest, path, value)))
    # the weight cache: a valid entry for the target's points, and damaged ones
    rig = Rig.load(rig_path, threads=1, cache=False)
    points = targets.cache_points(rig)
    entry = targets.cache_entry(rig, points)
    seeds.add("weight_cache", entry)
    meta, sep, npy = entry.partition(targets.WEIGHT_CACHE_SPLIT)
    seeds.add("weight_cache", meta + sep + npy[:-7])
    seeds.add("weight_cache", meta + sep + npy[:128])
    bad = bytearray(npy)
    bad[200] ^= 1
    seeds.add("weight_cache", meta + sep + bytes(bad))
    seeds.add("weight_cache", meta + sep + npy.replace(b"'<f4'", b"'<f8'"))
    seeds.add("weight_cache", meta + sep + struct.pack("<6sBB", b"\x93NUMPY", 2, 0) + npy[8:])
    seeds.add("weight_cache", b"{}" + sep + npy)


def batch_seeds(seeds):
    jobs = [
        {"jobs": [{"deform": {"rig": "t.rig", "asset": "teapot.obj",
                              "deformation": "cp.json:long_spout", "output": "o.obj"}}]},
        {"defaults": {"temperature": 1.0, "mode": "rigid"},
         "jobs": [{"train": {"asset": "teapot.obj", "control_points": "cp.json",
                             "output": "n.rig", "steps": 10}},
                  {"deform": {"rig": "n.rig", "asset": "teapot.obj",
                              "deformation": "cp.json", "temperature": [0.5, 1.0],
                              "output": "out/{deformation}_T{temperature:.2f}_{index:03d}.obj"}}]},
        {"jobs": [{"deform": {"rig": "t.rig", "asset": "teapot.obj", "deformation": "cp.json",
                              "animate": True, "output": "o.obj", "rig_sha256": "0" * 64,
                              "require_source_asset": True, "mode": ["rigid", "affine"]}}]},
    ]
    for j in jobs:
        seeds.add("batch", json.dumps(j))
    import yaml
    for j in jobs:
        seeds.add("batch", yaml.safe_dump(j))


def build(rig=None, quick=False, work=targets.WORK):
    work = Path(work)
    rig_path = work / "fixtures" / "teapot.rig"
    make_rig(rig_path, rig)
    seeds = Seeds(work / "corpus", limit=QUICK_SEEDS if quick else None)
    shared_seeds(seeds)
    with tempfile.TemporaryDirectory(dir=work) as tmp:
        test_seeds(seeds, Path(tmp), rig_path, quick=quick)
    manifest_seeds(seeds, rig_path, quick=quick)
    batch_seeds(seeds)
    # the differential targets also start from the seeds of their plain twins
    return seeds.counts


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", help="copy this rig as the fixture instead of training one")
    ap.add_argument("--quick", action="store_true", help="fewer test-case seeds (CI)")
    args = ap.parse_args()
    counts = build(args.rig, args.quick)
    for name in targets.TARGETS:
        print(f"corpus: {name:15s} {counts.get(name, 0):5d} seeds")


if __name__ == "__main__":
    main()
