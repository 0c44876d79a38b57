"""Batch ``shot:`` jobs on a real local Dask cluster: frame chunks spread over the
workers as clip layers, a killed worker's chunk redone, every frame present, a rerun that
does no work, one report row per chunk."""

import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("yaml")
pytest.importorskip("pxr")
from pxr import Usd  # noqa: E402
from test_shots import _key  # noqa: E402

from neuralmls.batch import run_batch  # noqa: E402
from neuralmls.bench_shots import BusyWorkerKiller  # noqa: E402
from neuralmls.cli import main  # noqa: E402

FRAMES = (1, 24)
CLIPS = 3
MOVES = {"spout_tip": (0.0, 0.08, -0.05), "lid_knob": (0.0, 0.03, 0.0)}


def _workspace(tmp_path, rig):
    import yaml

    from neuralmls.service import demo_stage
    shutil.copy(rig, tmp_path / "teapot.rig")
    shutil.copy(demo_stage(), tmp_path / "teapot.usda")
    assert main(["controls", str(tmp_path / "teapot.rig"), "-o", str(tmp_path / "c.usda"),
                 "-q"]) == 0
    _key(tmp_path / "c.usda", tmp_path / "anim.usda", MOVES, frames=FRAMES)
    manifest = tmp_path / "jobs.yaml"
    manifest.write_text(yaml.safe_dump({"jobs": [{"shot": {
        "rig": "teapot.rig", "asset": "teapot.usda", "controls": "anim.usda",
        "frames": f"{FRAMES[0]}:{FRAMES[1]}", "clips": CLIPS, "output": "out/shot.usda"}}]}))
    return manifest


def _flat_points(path, tc):
    stage = Usd.Stage.Open(Usd.Stage.Open(str(path)).Flatten())
    return stage.GetPrimAtPath("/Teapot/Body").GetAttribute("points")


def test_a_shot_on_dask_survives_a_killed_worker_and_reruns_do_nothing(tmp_path, cluster,
                                                                       teapot_rig):
    manifest = _workspace(tmp_path, teapot_rig)
    killer = BusyWorkerKiller(cluster)
    summary = run_batch(manifest, client=cluster, on_result=killer)
    assert killer.killed, "no worker was busy to kill"
    chunks = (FRAMES[1] - FRAMES[0]) // CLIPS + 1
    # (a chunk whose worker died after its completion record was written is found done
    # when Dask runs it again: counted as up to date)
    assert (summary.succeeded + summary.skipped, summary.failed) == (chunks + 1, 0)
    from test_batch import _report
    lines = _report(summary.report)
    assert sorted(r["kind"] for r in lines) == ["shot"] + ["shot-chunk"] * chunks  # a row a chunk
    assert all(r["status"] == "succeeded" for r in lines)
    pid, done_before = killer.killed[0]
    assert pid not in {r["worker_pid"] for r in lines[done_before:]}  # its chunk ran elsewhere
    out = tmp_path / "out" / "shot.usda"
    clips = sorted(p.name for p in (tmp_path / "out" / "shot.clips").iterdir())
    assert len(clips) == chunks and all(p.endswith(".usdc") for p in clips)  # no temporaries
    # every frame is there, and is the frame a single process writes
    single = tmp_path / "single.usda"
    assert main(["deform", str(tmp_path / "teapot.rig"), str(tmp_path / "teapot.usda"),
                 "--controls", str(tmp_path / "anim.usda"), "-o", str(single), "-q"]) == 0
    flat = Usd.Stage.Open(Usd.Stage.Open(str(out)).Flatten())
    ref = Usd.Stage.Open(str(single))
    attr = flat.GetPrimAtPath("/Teapot/Body").GetAttribute("points")
    assert attr.GetTimeSamples() == [float(t) for t in range(FRAMES[0], FRAMES[1] + 1)]
    for tc in attr.GetTimeSamples():
        want = np.array(ref.GetPrimAtPath("/Teapot/Body").GetAttribute("points").Get(tc))
        assert np.array(attr.Get(tc)).tobytes() == want.tobytes()

    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "out").rglob("*") if p.is_file()}
    again = run_batch(manifest, client=cluster)
    assert (again.succeeded, again.failed, again.skipped) == (0, 0, chunks + 1)  # no work
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    # a lost clip layer: only its chunk runs again; it writes the same bytes, so the
    # assembling job (waiting on it) finds its record matching and leaves the root alone
    (tmp_path / "out" / "shot.clips" / clips[2]).unlink()
    third = run_batch(manifest, client=cluster)
    assert (third.succeeded, third.skipped, third.failed) == (1, chunks, 0)
    assert (tmp_path / "out" / "shot.clips" / clips[2]).is_file()
    assert out.stat().st_mtime_ns == mtimes[out]


def test_shot_manifest_errors(tmp_path, teapot_rig):
    import yaml

    from neuralmls.manifest import ManifestError, load_jobs
    manifest = _workspace(tmp_path, teapot_rig)
    jobs = load_jobs(manifest)
    assert [j.kind for j in jobs].count("shot-chunk") == 8 and jobs[-1].kind == "shot"
    assert set(jobs[-1].needs) == {j.id for j in jobs[:-1]}
    for change, message in (({"frames": 80}, "write \"A:B\" in quotes"),
                            ({"clips": 0}, "clips: frames per clip layer"),
                            ({"controls": "missing.usda"}, "not found"),
                            ({"output": "out/shot.usdz"}, "root layer is .usd")):
        data = yaml.safe_load(manifest.read_text())
        data["jobs"][0]["shot"].update(change)
        bad = tmp_path / "bad.yaml"
        bad.write_text(yaml.safe_dump(data))
        with pytest.raises(ManifestError, match=message.replace("(", r"\(")):
            load_jobs(bad)
    data = yaml.safe_load(manifest.read_text())
    del data["jobs"][0]["shot"]["frames"]  # the controls' own time-code range
    bad = tmp_path / "range.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert [j.spec["frames"] for j in load_jobs(bad) if j.kind == "shot"] == [list(FRAMES)]
    assert Path(manifest).is_file()
