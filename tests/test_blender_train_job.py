"""The add-on's training runner (blender_addon/train_job.py, no bpy): the real
``neuralmls train`` in a subprocess, polled without blocking."""

import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NEURALMLS = Path(sys.executable).parent / "neuralmls"


@pytest.fixture(scope="module")
def train_job():
    if not NEURALMLS.exists():
        pytest.skip(f"no neuralmls executable next to {sys.executable}")
    pytest.importorskip("torch")
    sys.path.insert(0, str(ROOT / "blender_addon"))
    try:
        import train_job
    finally:
        sys.path.pop(0)
    return train_job


def _wait(job, limit=300):
    states, t0 = [], time.monotonic()
    while job.poll() == "running":
        states.append((job.step, job.total))
        assert time.monotonic() - t0 < limit
        time.sleep(0.05)
    return states


def test_training_reports_progress_and_writes_the_rig(train_job, teapot_paths, tmp_path):
    from neuralmls.runtime import Rig

    out = tmp_path / "t.rig"
    t0 = time.monotonic()
    job = train_job.TrainJob(NEURALMLS, teapot_paths[0], teapot_paths[1], out, steps=30)
    assert job.poll() == "running" and time.monotonic() - t0 < 2.0  # returned at once
    _wait(job)
    assert job.state == "done", job.message
    assert (job.step, job.total) == (30, 30) and job.fraction == 1.0
    assert job.message.startswith("trained 8 control points in 30 steps")
    assert Rig.load(out).k == 8


def test_a_failing_training_ends_with_its_one_error_line(train_job, teapot_paths, tmp_path):
    job = train_job.TrainJob(NEURALMLS, teapot_paths[0], tmp_path / "missing.json",
                             tmp_path / "t.rig", steps=5)
    _wait(job)
    assert job.state == "failed"
    assert job.message.startswith("neuralmls: error: ") and "missing.json" in job.message
    assert "\n" not in job.message and not (tmp_path / "t.rig").exists()


def test_cancel_stops_the_training_and_writes_nothing(train_job, teapot_paths, tmp_path):
    out = tmp_path / "t.rig"
    job = train_job.TrainJob(NEURALMLS, teapot_paths[0], teapot_paths[1], out, steps=100000)
    t0 = time.monotonic()
    while job.poll() == "running" and job.step is None and time.monotonic() - t0 < 120:
        time.sleep(0.05)  # training has started
    job.cancel()
    assert job.state == "cancelled" and job.poll() == "cancelled"
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_missing_executable_fails_in_one_line(train_job, tmp_path):
    job = train_job.TrainJob(tmp_path / "nope", "a.obj", "cp.json", tmp_path / "t.rig")
    assert job.poll() == "failed" and job.message.startswith("cannot run ")
