"""Batch manifests on a real Dask cluster: isolation, worker loss, reruns, validation."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("yaml")
pytest.importorskip("torch")

from neuralmls.batch import run_batch  # noqa: E402
from neuralmls.manifest import ManifestError, load_jobs  # noqa: E402
from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402

from conftest import SHAPES, USD, tree_hashes  # noqa: E402


def _workspace(tmp_path, shapes=("chair_b", "teapot")):
    for name in shapes:
        src = SHAPES / name
        if not src.exists():
            pytest.skip(f"shared data not found: {src}")
        shutil.copytree(src, tmp_path / name)
    return tmp_path


def _write(path, data):
    import yaml
    path.write_text(yaml.safe_dump(data))
    return path


def _report(path):
    """The report's job lines (one per finished job)."""
    return [rec for rec in _report_lines(path) if "job" in rec]


def _report_lines(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def _manifest(ws, extra_jobs=()):
    jobs = [
        {"train": {"asset": "chair_b/model.obj", "control_points": "chair_b/control_points.json",
                   "output": "rigs/chair_b.rig"}},
        {"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                   "output": "rigs/teapot.rig"}},
        {"deform": {"rig": "rigs/chair_b.rig", "asset": "chair_b/model.obj",
                    "deformation": "chair_b/control_points.json:paper",
                    "temperature": [0.5, 2.0], "output": "out/chair_{deformation}_T{temperature}.obj"}},
        {"deform": {"rig": "rigs/teapot.rig", "asset": "teapot/model.obj",
                    "deformation": ["teapot/control_points.json:long_spout",
                                    "teapot/control_points.json:wide_body"],
                    "output": "out/teapot_{deformation}.obj"}},
        *extra_jobs]
    return _write(ws / "jobs.yaml", {"defaults": {"temperature": 1.0, "mode": "rigid"},
                                     "jobs": jobs})


def test_manifest_with_a_corrupt_asset_and_a_rerun(tmp_path, cluster):
    ws = _workspace(tmp_path)
    (ws / "broken.obj").write_bytes(b"\x00\x01garbage" * 100)
    manifest = _manifest(ws, [{"deform": {"rig": "rigs/teapot.rig", "asset": "broken.obj",
                                          "deformation": "teapot/control_points.json:tall_lid",
                                          "output": "out/broken.obj"}}])
    inputs_before = tree_hashes(ws / "teapot")
    summary = run_batch(manifest, client=cluster)
    assert (summary.succeeded, summary.failed, summary.exit_code) == (6, 1, 1)
    lines = _report(summary.report)
    assert len(lines) == 7 and len({r["job"] for r in lines}) == 7
    bad = [r for r in lines if r["status"] == "failed"]
    assert len(bad) == 1 and "not a text OBJ file" in bad[0]["error"]
    assert not (ws / "out" / "broken.obj").exists()
    # (the chair's material library is copied beside its outputs: they are in another folder)
    assert {p.name for p in (ws / "out").iterdir()} == {
        "chair_paper_T0.5.obj", "chair_paper_T2.0.obj", "chair_paper_T0.5.mtl",
        "chair_paper_T2.0.mtl", "teapot_long_spout.obj", "teapot_wide_body.obj"}
    assert tree_hashes(ws / "teapot") == inputs_before
    # deform jobs sharing (rig, asset) ran as one task on one worker
    pids = {r["worker_pid"] for r in lines if r["output"].endswith(("T0.5.obj", "T2.0.obj"))}
    assert len(pids) == 1

    mtimes = {p: p.stat().st_mtime_ns for p in (ws / "out").iterdir()}
    again = run_batch(manifest, client=cluster)
    assert (again.succeeded, again.skipped, again.failed) == (0, 6, 1)  # only the bad one reruns
    assert {p: p.stat().st_mtime_ns for p in (ws / "out").iterdir()} == mtimes
    # a changed input invalidates exactly the jobs that read it
    cp = ws / "teapot" / "control_points.json"
    data = json.loads(cp.read_text())
    data["deformations"][0]["offsets"]["spout_tip"][1] += 0.01
    cp.write_text(json.dumps(data))
    third = run_batch(manifest, client=cluster)
    assert third.succeeded == 3 and third.skipped == 3  # teapot train + its 2 deforms


def test_killed_worker_jobs_are_retried_and_reported(tmp_path, cluster):
    ws = _workspace(tmp_path, shapes=("chair_b", "teapot", "shapenet_plane_2"))
    jobs = [{"train": {"asset": f"{s}/model.obj", "control_points": f"{s}/control_points.json",
                       "output": f"rigs/{s}_{seed}.rig", "seed": seed, "steps": 3000,
                       "confidence": 0.999, "objective": "paper"}}  # long, early-stopping jobs
            for s in ("chair_b", "teapot", "shapenet_plane_2") for seed in (0, 1)]
    manifest = _write(ws / "jobs.yaml", {"jobs": jobs})
    killed = []
    seen = []

    def kill_busy_worker(_result):
        seen.append(_result)
        if killed:
            return
        busy = [w for w, keys in cluster.processing().items() if keys]
        if not busy:
            return
        pids = cluster.run(os.getpid, workers=[busy[0]])
        pid = next(iter(pids.values()))
        os.kill(pid, signal.SIGKILL)
        killed.append((pid, len(seen)))

    summary = run_batch(manifest, client=cluster, on_result=kill_busy_worker)
    assert killed, "no worker was busy to kill"
    lines = _report(summary.report)
    assert sorted(r["index"] for r in lines) == list(range(6))  # every job, exactly once
    assert all(r["status"] == "succeeded" for r in lines), lines
    for r in lines:
        Rig.load(r["output"], cache=None)  # valid, complete rigs
    assert sorted(p.name for p in (ws / "rigs").iterdir()) == sorted(
        Path(r["output"]).name for r in lines)  # no temporary left by the killed worker
    pid, done_before = killed[0]
    assert pid not in {r["worker_pid"] for r in lines[done_before:]}  # its job ran elsewhere


@pytest.mark.parametrize("case,message", [
    ({"jobs": [{"render": {"asset": "a.obj"}}]}, "unknown job kind 'render'"),
    ({"jobs": [{"train": {"asset": "teapot/model.obj", "output": "r.rig"}}]},
     "missing field 'control_points'"),
    ({"jobs": [{"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                          "output": "r.rig", "colour": 3}}]}, "unknown field(s) colour"),
    ({"jobs": [{"train": {"asset": "../outside.obj", "control_points": "teapot/control_points.json",
                          "output": "r.rig"}}]}, "outside the manifest's folder"),
    ({"jobs": [{"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                          "output": "../../escape.rig"}}]}, "escapes the output root"),
    ({"jobs": [{"deform": {"rig": "nothing.rig", "asset": "teapot/model.obj",
                           "deformation": "teapot/control_points.json:tall_lid",
                           "output": "o.obj"}}]}, "nothing.rig not found"),
    ({"jobs": [{"deform": {"rig": "b.rig", "asset": "teapot/model.obj",
                           "deformation": "teapot/control_points.json:tall_lid", "output": "a.obj"}},
               {"train": {"asset": "a.obj", "control_points": "teapot/control_points.json",
                          "output": "b.rig"}}]}, "dependency cycle"),
    ({"jobs": [{"deform": {"rig": "x.rig", "asset": "teapot/model.obj", "temperature": [1, 2],
                           "deformation": "teapot/control_points.json:tall_lid", "output": "o.obj"}}]},
     "is also written by job"),
    ({"jobs": [{"deform": {"rig": "x.rig", "asset": "teapot/model.obj", "temperature": -1,
                           "deformation": "teapot/control_points.json:tall_lid", "output": "o.obj"}}]},
     "must be a number in"),
    ({"jobs": []}, "non-empty 'jobs' list"),
])
def test_invalid_manifests_rejected_before_any_work(tmp_path, capsys, case, message):
    ws = _workspace(tmp_path, shapes=("teapot",))
    (ws / "x.rig").write_bytes(b"placeholder")  # exists, so only the tested problem remains
    manifest = _write(ws / "jobs.yaml", case)
    before = tree_hashes(ws)
    rc = main(["batch", str(manifest), "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert tree_hashes(ws) == before  # no report, no outputs, nothing created
    with pytest.raises(ManifestError):
        load_jobs(manifest)


def test_malformed_yaml(tmp_path, capsys):
    (tmp_path / "jobs.yaml").write_text("jobs: [ {train: \n")
    assert main(["batch", str(tmp_path / "jobs.yaml")]) == 2
    assert "malformed manifest" in capsys.readouterr().err


def test_usd_jobs_and_local_pool_cli(tmp_path, capsys):
    sedan = USD / "mini_car_kit"
    if not sedan.exists():
        pytest.skip("shared USD data not found")
    ws = tmp_path
    shutil.copytree(sedan, ws / "kit")
    shutil.copy(Path(__file__).parent / "data" / "sedan_control_points.json", ws / "cp.json")
    stage = "kit/assets/vehicles/sedan/asset/sedanFullAsset.usda"
    manifest = _write(ws / "jobs.yaml", {"jobs": [
        {"train": {"asset": stage, "control_points": "cp.json", "output": "sedan.rig"}},
        {"deform": {"rig": "sedan.rig", "asset": stage, "deformation": "cp.json:lift_roof",
                    "output": "out/sedan_{deformation}_{index}.usda", "flatten": [False, True]}}]})
    rc = main(["batch", str(manifest), "--workers", "1", "--json", "--report",
               str(ws / "r.jsonl")])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["succeeded"] == 3 and out["failed"] == 0
    from pxr import Sdf, Usd
    written = sorted((ws / "out").glob("*.usda"))
    assert len(written) == 2
    for p in written:
        assert Usd.Stage.Open(str(p)) is not None
    layers = [Sdf.Layer.FindOrOpen(str(p)) for p in written]  # keep the handles alive
    assert sorted(len(layer.subLayerPaths) for layer in layers) == [0, 1]


def test_existing_scheduler_with_separate_workers(tmp_path, capsys):
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _manifest(ws)
    data = __import__("yaml").safe_load(manifest.read_text())
    data["jobs"] = [j for j in data["jobs"] if "teapot" in json.dumps(j)]
    _write(manifest, data)
    bin_dir = Path(sys.executable).parent
    dask = str(bin_dir / "dask")
    if not Path(dask).exists():
        pytest.skip("dask CLI not installed")
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__LOGGING__DISTRIBUTED="error")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), "scheduler did not start"
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([dask, "worker", "--scheduler-file", str(sched_file),
                                       "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      env=env))
        rc = main(["batch", str(manifest), "--scheduler", address, "--json"])
        out = json.loads(capsys.readouterr().out)
        assert rc == 0 and out["succeeded"] == 3 and out["failed"] == 0
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _manifest(ws)
    data = __import__("yaml").safe_load(manifest.read_text())
    data["jobs"] = data["jobs"][1:2]
    _write(manifest, data)
    rc = main(["batch", str(manifest), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot reach the Dask scheduler" in err


def _dask_scheduler(tmp_path):
    """(process, address) of a real ``dask scheduler`` with no workers."""
    dask = Path(sys.executable).parent / "dask"
    if not dask.exists():
        pytest.skip("dask CLI not installed")
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__LOGGING__DISTRIBUTED="error")
    proc = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(sched_file)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 60
    while not sched_file.exists() and time.time() < deadline:
        time.sleep(0.2)
    if not sched_file.exists():
        proc.kill()
        pytest.fail("scheduler did not start")
    return proc, json.loads(sched_file.read_text())["address"]


def test_a_scheduler_without_workers_fails_the_jobs_instead_of_waiting(tmp_path, capsys):
    """Nobody attached workers to the scheduler: after --worker-wait seconds every job
    left is reported failed, saying why, and the batch exits 1 (it used to wait forever)."""
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _manifest(ws)
    data = __import__("yaml").safe_load(manifest.read_text())
    data["jobs"] = [j for j in data["jobs"] if "teapot" in json.dumps(j)]
    _write(manifest, data)
    proc, address = _dask_scheduler(tmp_path)
    try:
        start = time.time()
        rc = main(["batch", str(manifest), "--scheduler", address, "--worker-wait", "3",
                   "--json"])
        elapsed = time.time() - start
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    captured = capsys.readouterr()
    assert captured.out, (rc, captured.err[-2000:])
    out = json.loads(captured.out)
    lines = _report(Path(out["report"]))
    assert rc == 1 and out["succeeded"] == 0 and out["failed"] == len(lines) > 0
    assert all("no Dask worker for 3 s" in ln["error"] for ln in lines)
    assert elapsed < 60


@pytest.mark.parametrize("value", ["0", "-1", "abc", "1e9"])
def test_worker_wait_must_be_a_sane_number_of_seconds(tmp_path, capsys, value):
    manifest = tmp_path / "jobs.yaml"
    manifest.write_text("jobs: []\n")
    assert main(["batch", str(manifest), "--worker-wait", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--worker-wait" in err[0]


def test_a_hostile_report_is_read_as_untrusted(tmp_path, cluster):
    """Report lines and completion records are untrusted: an unhashable job id, nesting
    deep enough to overflow a parser, inputs of the wrong kind - ignored or read as 'not
    done', never a crash; a
    report that is a FIFO is refused in one line before anything runs."""
    from neuralmls.runtime.errors import OutputError
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _manifest(ws)
    data = __import__("yaml").safe_load(manifest.read_text())
    data["jobs"] = [j for j in data["jobs"] if "teapot" in json.dumps(j)]
    _write(manifest, data)
    first = run_batch(manifest, client=cluster)
    assert first.failed == 0 and first.succeeded == 3
    report = Path(first.report)
    lines = _report(report)
    for rec in lines:
        rec["inputs"] = [1, 2]  # wrong kind: the job is not up to date
    hostile = ['{"job": ["a"], "status": "succeeded"}', "[" * 100_000, "\ufeff{", "null"]
    report.write_text("\n".join(hostile + [json.dumps(r) for r in lines]) + "\n")
    from neuralmls.batch import RECORD_FOLDER
    for rec in (ws / RECORD_FOLDER).glob("*.json"):  # completion records are untrusted too
        rec.write_text("[" * 100_000)
    again = run_batch(manifest, client=cluster)
    assert again.failed == 0 and again.succeeded == 3 and again.skipped == 0
    report.unlink()
    os.mkfifo(report)
    with pytest.raises(OutputError, match="not a regular file"):
        run_batch(manifest, client=cluster)


def test_require_source_asset_in_a_deform_job(tmp_path, teapot_rig):
    """require_source_asset: true (as deform --require-source-asset) fails a job whose
    asset is not the rig's source asset (exit code 3 in the report, nothing written);
    other values are refused when the manifest is validated."""
    from neuralmls.batch import run_task
    from neuralmls.batch import _payload as payload_of
    ws = _workspace(tmp_path, shapes=("teapot",))
    shutil.copy(teapot_rig, ws / "t.rig")
    text = (ws / "teapot" / "model.obj").read_text()
    (ws / "other.obj").write_text(text.replace("0.171707", "0.171"))
    deform = {"rig": "t.rig", "deformation": "teapot/control_points.json:tall_lid"}
    manifest = _write(ws / "jobs.yaml", {"jobs": [
        {"deform": dict(deform, asset="other.obj", output="strict.obj", require_source_asset=True)},
        {"deform": dict(deform, asset="other.obj", output="lenient.obj")},
        {"deform": dict(deform, asset="teapot/model.obj", output="own.obj",
                        require_source_asset=True)}]})
    records = ws / ".neuralmls-batch"  # as run_batch makes it
    records.mkdir()
    results = {r["output"]: r for job in load_jobs(manifest)
               for r in run_task([payload_of(job, records)])}
    strict = results[str(ws / "strict.obj")]
    assert strict["status"] == "failed" and strict["exit_code"] == 3
    assert "not the rig's source asset" in strict["error"] and not (ws / "strict.obj").exists()
    lenient = results[str(ws / "lenient.obj")]
    assert lenient["status"] == "succeeded", lenient.get("error")
    assert results[str(ws / "own.obj")]["status"] == "succeeded"
    _write(manifest, {"jobs": [{"deform": dict(deform, asset="other.obj", output="x.obj",
                                               require_source_asset="yes")}]})
    with pytest.raises(ManifestError, match="require_source_asset must be true or false"):
        load_jobs(manifest)


# ------------------------------------------------------------------ failures named at the end
def test_failed_jobs_are_named_at_the_end_of_the_run(tmp_path, cluster, capsys):
    """A run with failed jobs names each one (job id, output, one-line error) at the end:
    on the console, in --json and in the report's summary line."""
    ws = _workspace(tmp_path, shapes=("teapot",))
    (ws / "broken.obj").write_bytes(b"\x00\x01garbage" * 100)
    manifest = _write(ws / "jobs.yaml", {"jobs": [
        {"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                   "output": "rigs/teapot.rig", "steps": 5}},
        {"train": {"asset": "broken.obj", "control_points": "teapot/control_points.json",
                   "output": "rigs/broken.rig", "steps": 5}},
        {"deform": {"rig": "rigs/teapot.rig", "asset": "teapot/model.obj",
                    "deformation": "teapot/control_points.json:tall_lid",
                    "output": "out/good.obj"}},
        {"deform": {"rig": "rigs/teapot.rig", "asset": "broken.obj",
                    "deformation": "teapot/control_points.json:tall_lid",
                    "output": "out/broken.obj"}},
        {"deform": {"rig": "rigs/broken.rig", "asset": "teapot/model.obj",
                    "deformation": "teapot/control_points.json:wide_body",
                    "output": "out/orphan.obj"}}]})
    address = cluster.scheduler_info()["address"]
    rc = main(["batch", str(manifest), "--scheduler", address, "--quiet"])
    captured = capsys.readouterr()
    assert rc == 1
    failed = {r["job"]: r for r in _report(ws / "jobs.report.jsonl") if r["status"] == "failed"}
    assert sorted(r["index"] for r in failed.values()) == [1, 3, 4]
    # --quiet still names the failures (on stderr): one line each, in job order
    named = [ln for ln in captured.err.splitlines() if ln.startswith("failed: ")]
    assert len(named) == 3, captured.err
    for line, (job_id, rec) in zip(named, sorted(failed.items(), key=lambda kv: kv[1]["index"]),
                                   strict=True):
        assert line.startswith(f"failed: {job_id} (job {rec['index']}) -> {rec['output']}: ")
    assert "not a text OBJ file" in named[0] and "not a text OBJ file" in named[1]
    train_id = next(j for j, r in failed.items() if r["index"] == 1)
    assert f"a job it depends on failed: {train_id} (job 1)" in named[2]

    rc = main(["batch", str(manifest), "--scheduler", address])  # the failed jobs run again
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 1 and out[0].startswith("0 succeeded, 3 failed, 2 skipped (up to date)")
    assert [ln.split(" -> ")[0] for ln in out[1:]] == [
        f"failed: {j} (job {r['index']})" for j, r in sorted(failed.items(),
                                                           key=lambda kv: kv[1]["index"])]

    rc = main(["batch", str(manifest), "--scheduler", address, "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 1 and doc["failed"] == 3 and doc["skipped"] == 2
    assert [(f["job"], f["index"], f["output"]) for f in doc["failures"]] == [
        (j, r["index"], r["output"]) for j, r in sorted(failed.items(),
                                                        key=lambda kv: kv[1]["index"])]
    assert all(f["error"] and "\n" not in f["error"] for f in doc["failures"])
    # the report ends each run with a summary line naming the same jobs
    summaries = [rec["summary"] for rec in _report_lines(ws / "jobs.report.jsonl")
                 if "summary" in rec]
    assert len(summaries) == 3 and summaries[-1]["failures"] == doc["failures"]
    assert (summaries[-1]["failed"], summaries[-1]["skipped"]) == (3, 2)


# ------------------------------------------------------------------ deformation names, validated
def _deform_case(deformation, rig="r.rig", train=True):
    jobs = [{"deform": {"rig": rig, "asset": "teapot/model.obj", "deformation": deformation,
                        "output": "out/o.obj"}}]
    if train:  # and jobs expanded before the one named: messages give the manifest's entry
        jobs.insert(0, {"train": {"asset": "teapot/model.obj", "seed": [1, 2],
                                  "control_points": "teapot/control_points.json",
                                  "output": "{index}.rig"}})
        jobs.insert(0, {"train": {"asset": "teapot/model.obj",
                                  "control_points": "teapot/control_points.json", "output": rig}})
        jobs[-1]["deform"]["rig"] = rig
    return {"jobs": jobs}


@pytest.mark.parametrize("case,message", [
    (_deform_case("teapot/control_points.json:papr"),
     "jobs.yaml: jobs[2].deformation: teapot/control_points.json: no deformation named 'papr' "
     "(available: 'long_spout', 'tall_lid', 'wide_body')"),
    (_deform_case("teapot/control_points.json:tall_lit"),
     "no deformation named 'tall_lit'; did you mean 'tall_lid'?"),
    (_deform_case("teapot/control_points.json"), "holds 3 deformations; name one"),
    (_deform_case("typo.json:lift"),
     "jobs[2].deformation: typo.json: deformation 'lift' moves control point 'spout_tipp' "
     "(in offsets), which the file does not have; did you mean 'spout_tip'?"),
    (_deform_case("renamed.json:lift"),  # its own list differs from the rig's
     "renamed.json: control-point names differ from the rig's (jobs[0] trains it from "
     "teapot/control_points.json) (not in the rig: 'spout_end'; missing: 'spout_tip')"),
    (_deform_case("malformed.json:lift"), "jobs[2].deformation: "),
    (_deform_case("only.json:lift"),  # a deformation-only file: checked against the training file
     "moves control point 'lid_knb' (in targets), which the rig's (jobs[0] trains it from "
     "teapot/control_points.json) does not have; did you mean 'lid_knob'?"),
])
def test_misspelled_deformation_and_control_point_names_fail_validation(
        tmp_path, capsys, case, message):
    """Names are checked before anything runs, against the deformation file's own lists,
    or the training file of the rig a job trains; one line with the closest name."""
    ws = _workspace(tmp_path, shapes=("teapot",))
    cp = json.loads((ws / "teapot" / "control_points.json").read_text())
    cp["deformations"] = [{"name": "lift", "offsets": {"spout_tipp": [0, 0.1, 0]}}]
    (ws / "typo.json").write_text(json.dumps(cp))
    for c in cp["control_points"]:
        c["name"] = "spout_end" if c["name"] == "spout_tip" else c["name"]
    cp["deformations"] = [{"name": "lift", "offsets": {"spout_end": [0, 0.1, 0]}}]
    (ws / "renamed.json").write_text(json.dumps(cp))
    (ws / "malformed.json").write_text('{"deformations": [')
    (ws / "only.json").write_text(json.dumps(
        {"deformations": [{"name": "lift", "targets": {"lid_knb": [0, 1, 0]}}]}))
    manifest = _write(ws / "jobs.yaml", case)
    before = tree_hashes(ws)
    rc = main(["batch", str(manifest), "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert tree_hashes(ws) == before  # nothing ran, nothing was written


def test_deformation_names_are_checked_against_an_existing_rig(tmp_path):
    """Where the rig already exists (and no job trains it), a deformation-only file is
    checked against the rig's control points; an unreadable rig is left to its job."""
    from conftest import _train
    ws = _workspace(tmp_path, shapes=("teapot",))
    (ws / "rigs").mkdir()
    _train(ws / "teapot" / "model.obj", ws / "teapot" / "control_points.json",
           ws / "rigs" / "teapot.rig", max_steps=5)
    (ws / "moves.json").write_text(json.dumps({"deformations": [
        {"name": "good", "offsets": {"lid_knob": [0, 0.1, 0]}},
        {"name": "bad", "offsets": {"lid_knob": [0, 0.1, 0], "handel_top": [0, 0.1, 0]}}]}))
    (ws / "junk.rig").write_bytes(b"not a rig")
    good = _write(ws / "good.yaml", _deform_case("moves.json:good", "rigs/teapot.rig", False))
    assert len(load_jobs(good)) == 1
    bad = _write(ws / "bad.yaml", _deform_case("moves.json:bad", "rigs/teapot.rig", False))
    with pytest.raises(ManifestError, match=r"moves control point 'handel_top' \(in offsets\), "
                       r"which the rig's \(rigs/teapot.rig\) does not have; did you mean "
                       r"'handle_top'\?"):
        load_jobs(bad)
    junk = _write(ws / "junk.yaml", _deform_case("moves.json:bad", "junk.rig", False))
    assert len(load_jobs(junk)) == 1  # cannot tell: the job fails at run time, reported


# ------------------------------------------------------------------ idempotence under recomputation
def test_a_recomputed_train_never_rewrites_the_rig_its_deforms_used(tmp_path, cluster,
                                                                   monkeypatch):
    """The worker holding a finished train's result is SIGKILLed while a client still wants
    that result, so Dask recomputes the train on another worker. The recomputation finds
    the job's completion record and does nothing: the rig keeps the bytes its deforms
    read, every output is valid, and a rerun does no work."""
    from distributed import Future
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _write(ws / "jobs.yaml", {"jobs": [
        {"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                   "output": "rigs/teapot.rig", "steps": 5}},
        {"deform": {"rig": "rigs/teapot.rig", "asset": "teapot/model.obj",
                    "deformation": ["teapot/control_points.json:long_spout",
                                    "teapot/control_points.json:tall_lid",
                                    "teapot/control_points.json:wide_body"],
                    "temperature": [0.5, 2.0], "output": "out/{deformation}_T{temperature}.obj"}}]})
    rig = ws / "rigs" / "teapot.rig"
    held = []  # a second client-side reference to every task: the scheduler must keep them
    submit = cluster.submit

    def submit_and_hold(*args, **kwargs):
        future = submit(*args, **kwargs)
        held.append(Future(future.key, cluster))
        return future

    monkeypatch.setattr(cluster, "submit", submit_and_hold)
    killed = {}

    def kill_the_trains_worker(res):
        if res["kind"] == "train" and not killed:
            killed.update(pid=res["worker_pid"], rig=rig.read_bytes())
            os.kill(res["worker_pid"], signal.SIGKILL)

    summary = run_batch(manifest, client=cluster, on_result=kill_the_trains_worker)
    monkeypatch.undo()
    assert (summary.succeeded, summary.failed) == (7, 0)
    recomputed = held[0].result(timeout=120)  # Dask ran the lost train again, elsewhere
    del held[:]
    assert recomputed[0]["worker_pid"] != killed["pid"]
    assert rig.read_bytes() == killed["rig"]  # never rewritten
    assert recomputed[0]["status"] == "succeeded" and recomputed[0].get("reused") is True
    Rig.load(rig, cache=None)
    lines = _report(summary.report)
    assert sorted(r["index"] for r in lines) == list(range(7))
    rig_sha = hashlib.sha256(killed["rig"]).hexdigest()
    source_vertices = (ws / "teapot" / "model.obj").read_text().count("\nv ")
    for r in lines:
        assert hashlib.sha256(Path(r["output"]).read_bytes()).hexdigest() == r["output_sha256"]
        if r["kind"] == "deform":
            assert r["inputs"][str(rig)] == rig_sha  # made with the rig that is on disk
            assert Path(r["output"]).read_text().count("\nv ") == source_vertices
    assert sorted(p.name for p in (ws / "out").iterdir()) == sorted(
        Path(r["output"]).name for r in lines if r["kind"] == "deform")  # no temporaries

    mtimes = {p: p.stat().st_mtime_ns for p in [rig, *(ws / "out").iterdir()]}
    again = run_batch(manifest, client=cluster)
    assert (again.succeeded, again.failed, again.skipped) == (0, 0, 7)  # no work
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes


def test_completion_records_survive_a_lost_report_and_are_untrusted(tmp_path, cluster):
    """The completion records alone say a job is done (a report lost, or never written by
    a client that died); a corrupt record reads as not done, never a crash."""
    from neuralmls.batch import RECORD_FOLDER
    ws = _workspace(tmp_path, shapes=("teapot",))
    manifest = _write(ws / "jobs.yaml", {"jobs": [
        {"train": {"asset": "teapot/model.obj", "control_points": "teapot/control_points.json",
                   "output": "rigs/teapot.rig", "steps": 5}},
        {"deform": {"rig": "rigs/teapot.rig", "asset": "teapot/model.obj",
                    "deformation": "teapot/control_points.json:tall_lid",
                    "output": "out/tall.obj"}}]})
    first = run_batch(manifest, client=cluster)
    assert first.succeeded == 2
    Path(first.report).unlink()
    again = run_batch(manifest, client=cluster)
    assert (again.succeeded, again.skipped) == (0, 2)
    Path(first.report).unlink()
    records = sorted((ws / RECORD_FOLDER).glob("*.json"))
    assert len(records) == 2
    records[0].write_bytes(b"\x00{not json")
    records[1].write_text(json.dumps({"format": "neuralmls-batch-record", "version": 1,
                                      "job": ["x"], "inputs": "nope"}))
    third = run_batch(manifest, client=cluster)
    assert (third.succeeded, third.failed) == (2, 0)
