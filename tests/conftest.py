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
    from neuralmls.cli import demo_paths
    return demo_paths()


def _train(asset, cps, out, **cfg):
    pytest.importorskip("torch")
    from neuralmls.training import TrainConfig

    from neuralmls.cli import train_rig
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
