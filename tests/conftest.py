"""Shared fixtures: the real assets in ../shared/data and rigs trained on them once."""

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("NEURALMLS_SHARED_DATA", ROOT.parent / "shared" / "data"))
SHAPES = SHARED / "shapes"
USD = SHARED / "usd"


def shape_dir(name):
    folder = SHAPES / name
    if not (folder / "model.obj").exists():
        pytest.skip(f"shared data not found at {folder} (set NEURALMLS_SHARED_DATA)")
    return folder


def file_sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def tree_hashes(folder):
    """{relative path: sha256} of every file under ``folder``."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): file_sha(p) for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def teapot_paths():
    from neuralmls.service import demo_paths
    return demo_paths()


def _train(asset, cps, out, **cfg):
    pytest.importorskip("torch")
    from neuralmls.training import TrainConfig

    from neuralmls.service import train_rig
    report = train_rig(asset, cps, out, TrainConfig(**cfg))
    return report


@pytest.fixture(scope="session")
def teapot_rig(tmp_path_factory, teapot_paths):
    """Path of a default rig trained on the bundled teapot."""
    out = tmp_path_factory.mktemp("rigs") / "teapot.rig"
    _train(teapot_paths[0], teapot_paths[1], out)
    return out


@pytest.fixture(scope="session")
def trained_rig(tmp_path_factory):
    """Factory: rig path for a shared shape (trained once per session)."""
    cache = {}

    def get(name):
        if name not in cache:
            folder = shape_dir(name)
            out = tmp_path_factory.mktemp("rigs") / f"{name}.rig"
            _train(folder / "model.obj", folder / "control_points.json", out)
            cache[name] = out
        return cache[name]

    return get


def rewrite_rig(src, dst, manifest=None, model=None):
    """The rig at ``src`` written to ``dst`` with its manifest and/or model bytes edited
    (callables) and the package digest recomputed: an author who fixes the checksum."""
    import zipfile

    from neuralmls.runtime.rig_format import MANIFEST_NAME, MODEL_NAME, package_digest
    with zipfile.ZipFile(src) as zf:
        m = json.loads(zf.read(MANIFEST_NAME))
        b = zf.read(MODEL_NAME)
    m, b = (manifest(m) if manifest else m), (model(b) if model else b)
    m = dict(m, package_sha256=package_digest(m, b))
    with zipfile.ZipFile(dst, "w") as zf:
        zf.writestr(MANIFEST_NAME, json.dumps(m))
        zf.writestr(MODEL_NAME, b)
    return dst


def write_json(path, data):
    Path(path).write_text(json.dumps(data))
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from neuralmls.runtime.mls import quaternion_to_matrix
    return quaternion_to_matrix(q[None])[0]


@pytest.fixture(params=["numpy", "compiled"])
def solver(request, monkeypatch):
    """Run a test on the numpy MLS path and on the compiled kernel (rigid/similarity)."""
    from neuralmls.runtime import mls, mls_kernel
    if request.param == "compiled" and mls_kernel.kernel() is None:
        pytest.skip(mls_kernel.status())
    monkeypatch.setattr(mls, "use_kernel", request.param == "compiled")
    return request.param


# ----------------------------------------------------------------------------- smooth mesh
LIFT = {"top": [0.1, 0.0, 0.35], "px": [0.15, 0.0, 0.1]}


def smooth_mesh(subdivisions=4):
    """A bumpy subdivided sphere (vertices (n, 3), triangles (t, 3)) with uv."""
    import trimesh
    m = trimesh.creation.icosphere(subdivisions)
    v = np.array(m.vertices)
    r = 1 + 0.15 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1]) + 0.1 * v[:, 2] ** 2
    return v * r[:, None] * [1.0, 0.8, 0.9], np.array(m.faces)


def vertex_normals(points, faces):
    """Angle-weighted vertex normals (n, 3) of a triangle mesh (trimesh's own code)."""
    import trimesh
    mesh = trimesh.Trimesh(points, faces, process=False)
    return trimesh.geometry.weighted_vertex_normals(len(points), faces, mesh.face_normals,
                                                    mesh.face_angles)


def write_smooth_obj(path, v, f, vn):
    uv = np.c_[np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5, v[:, 2] * 0.5 + 0.5]
    text = ("# smooth mesh\nmtllib m.mtl\no ball\n"
            + "".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
            + "".join(f"vt {a:.6f} {b:.6f}\n" for a, b in uv)
            + "".join(f"vn {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in vn)
            + "usemtl skin\ns 1\n"
            + "".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}\n" for a, b, c in f + 1))
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def ball(tmp_path_factory):
    """(folder, rig, obj path, vertices, faces, rest normals) of the smooth test mesh."""
    pytest.importorskip("trimesh")
    from neuralmls.runtime import Rig
    folder = tmp_path_factory.mktemp("ball")
    v, f = smooth_mesh()
    vn = vertex_normals(v, f)
    obj = write_smooth_obj(folder / "ball.obj", v, f, vn)
    picks = {"top": np.argmax(v[:, 2]), "bottom": np.argmin(v[:, 2]), "px": np.argmax(v[:, 0]),
             "nx": np.argmin(v[:, 0]), "py": np.argmax(v[:, 1]), "ny": np.argmin(v[:, 1])}
    cps = {"control_points": [{"name": n, "position": v[i].tolist()} for n, i in picks.items()],
           "deformations": [{"name": "lift", "offsets": LIFT}]}
    (folder / "cp.json").write_text(json.dumps(cps))
    _train(obj, folder / "cp.json", folder / "ball.rig")
    return folder, Rig.load(folder / "ball.rig"), obj, v, f, vn


def lift_targets(rig):
    q = rig.control_points.copy()
    for i, name in enumerate(rig.names):
        q[i] += LIFT.get(name, (0.0, 0.0, 0.0))
    return q


@pytest.fixture(scope="module")
def cluster():
    """A real local Dask cluster (two worker processes) and its client, per test module."""
    from distributed import Client, LocalCluster
    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                     silence_logs=50)
    client = Client(c)
    yield client
    client.close()
    c.close()
