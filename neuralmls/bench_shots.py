"""``neuralmls bench``, section 9: shots (``deform --controls``; docs/shots.md).

On a >= 100k-point stage (the teapot subdivided 3x, twice: once under a moved, turned
Xform; crate), with control prims keyed over the frames:

a. per-frame cost, on the stage with vertex normals: a shot of FRAMES_COST frames
   (weights cached, as value clips) against one in-process deform of one frame of the
   same stage (MLS + normals + write of a layer), both with the stage open and the same
   warm weights: ratio = (shot s / frames) / one frame s;
b. peak resident memory of a fresh ``neuralmls deform --controls --clips`` process for
   FRAMES_SHORT and FRAMES_LONG frames (usdc clips; the stage without normals, whose
   refit costs ~1 s a frame here and does not change what is kept): long / short;
c. a BATCH_FRAMES-frame shot (no normals) as a batch ``shot:`` job on a local Dask
   cluster of 2 workers, one of them SIGKILLed while it deforms a chunk: every frame is
   present afterwards (each clip layer's time samples), and a rerun does no work.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FRAMES_COST = 20
FRAMES_SHORT = 100
FRAMES_LONG = 400
BATCH_FRAMES = 200
CLIP_FRAMES = 10


def shot_stage(path, points, faces, normals=True):
    """The bench's shot stage: the mesh twice (``/World/large`` and a moved, turned copy
    ``/World/moved/copy``), Y up, metres, crate; vertex normals or none."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    from .bench_files import _write_stage
    _write_stage(path, points, faces)
    stage = Usd.Stage.Open(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    xf = UsdGeom.Xform.Define(stage, "/World/moved")
    xf.AddTranslateOp().Set(Gf.Vec3d(0.03, 0.0, 0.02))
    xf.AddRotateYOp().Set(15.0)
    if not normals:
        stage.GetPrimAtPath("/World/large").RemoveProperty("normals")
    layer = stage.GetRootLayer()
    Sdf.CopySpec(layer, Sdf.Path("/World/large"), layer, Sdf.Path("/World/moved/copy"))
    layer.Save()
    return 2 * len(points)


def keyed_controls(rig_path, stage, out, frames, folder):
    """Controls of the rig keyed over frames 1..frames: the first control circles, the
    second rises (``neuralmls controls``, then pxr as an animator's DCC would)."""
    from pxr import Gf, Usd, UsdGeom

    from .shots import write_controls
    base = Path(folder) / "controls_rest.usda"
    write_controls(rig_path, base, stage=stage)
    st = Usd.Stage.Open(str(base))
    st.SetStartTimeCode(1)
    st.SetEndTimeCode(frames)
    prims = [p for p in st.Traverse() if p.IsA(UsdGeom.Xform)]  # the control prims
    for i, prim in enumerate(prims[:2]):
        op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
        rest = op.Get()
        for f in range(1, frames + 1):
            a = 2 * np.pi * f / 48
            d = (0.03 * np.sin(a), 0.03 * (1 - np.cos(a)), 0.0) if i == 0 else (0, 0.02 * f / frames, 0)
            op.Set(rest + Gf.Vec3d(*map(float, d)), f)
    st.GetRootLayer().Export(str(out))
    return out


def per_frame_cost(rig_path, stage, controls, folder, frames, repeat):
    """(a): {one_frame_s, shot_s, frames, per_frame_s, ratio}."""
    from neuralmls.runtime import Rig, WeightCache
    from neuralmls.runtime.deform import deform_asset
    from neuralmls.runtime.shot import PieceWeights, deform_shot, open_shot, shot_frames
    rig = Rig.load(rig_path, cache=WeightCache(directory=Path(folder) / "cache"))
    asset = open_shot(stage)
    frame_list = shot_frames(rig, asset, controls, (1, frames))
    one = Path(folder) / "one_frame.usdc"
    warm = PieceWeights(rig)
    deform_asset(rig, asset, one, frames=frame_list[:1], weights=warm)  # weights computed
    best_one = float("inf")
    for i in range(max(2, repeat)):
        fresh = open_shot(stage)  # a fresh override layer: that one frame's only
        best_one = min(best_one, _timed(lambda a=fresh, i=i: deform_asset(
            rig, a, one, frames=[frame_list[i + 1]], weights=warm)))
    best_shot = float("inf")
    for r in range(max(1, repeat)):
        shot = open_shot(stage)  # (opening the stage is not a frame's cost)
        out = Path(folder) / f"shot_{r}.usdc"
        best_shot = min(best_shot, _timed(lambda shot=shot, out=out: deform_shot(
            rig, shot, out, frame_list, clips=CLIP_FRAMES)))
    per_frame = best_shot / frames
    return {"points": len(asset.points), "frames": frames, "one_frame_s": best_one,
            "shot_s": best_shot, "per_frame_s": per_frame, "ratio": per_frame / best_one}


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


_DRIVER = """
import sys
from neuralmls.cli import main
code = main(sys.argv[1:])
peak = [ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")][0]
print("PEAK", code, peak)
"""


def peak_rss(rig_path, stage, controls, out, frames, cache_dir):
    """Peak RSS (MB) of a fresh ``neuralmls deform --controls --clips`` over 1..frames."""
    argv = ["deform", str(rig_path), str(stage), "--controls", str(controls), "--frames",
            f"1:{frames}", "--clips", str(CLIP_FRAMES), "-o", str(out), "--cache-dir",
            str(cache_dir), "-q"]
    proc = subprocess.run([sys.executable, "-c", _DRIVER, *argv], capture_output=True,
                          text=True, check=False)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("PEAK")), None)
    if line is None or line.split()[1] != "0":
        raise RuntimeError((proc.stderr.strip().splitlines() or ["failed"])[-1][:300])
    return int(line.split()[2]) / 1024


class BusyWorkerKiller:
    """An ``on_result`` callback of :func:`neuralmls.batch.run_batch` that SIGKILLs one
    busy worker of ``client`` at the first result of ``kind`` (once). ``seen``: the
    results so far; ``killed``: [(pid, results seen when it was killed)]."""

    def __init__(self, client, kind="shot-chunk"):
        self.client, self.kind = client, kind
        self.seen, self.killed = [], []

    def __call__(self, res):
        self.seen.append(res)
        if self.killed or res["kind"] != self.kind:
            return
        busy = [w for w, keys in self.client.processing().items() if keys]
        if busy:
            pid = next(iter(self.client.run(os.getpid, workers=[busy[0]]).values()))
            os.kill(pid, signal.SIGKILL)
            self.killed.append((pid, len(self.seen)))


def batch_with_a_killed_worker(rig_path, stage, controls, folder, frames):
    """(c): a shot job on LocalCluster(2), a busy worker SIGKILLed at the first chunk's
    result; then the frames present and a rerun's work."""
    import yaml
    from distributed import Client, LocalCluster
    from pxr import Sdf

    from .batch import run_batch
    from .manifest import load_jobs
    manifest = Path(folder) / "shot_jobs.yaml"
    manifest.write_text(yaml.safe_dump({"allow_outside_paths": True, "jobs": [{"shot": {
        "rig": str(rig_path), "asset": str(stage), "controls": str(controls),
        "frames": f"1:{frames}", "clips": CLIP_FRAMES, "output": "batch_out/shot.usdc"}}]}))
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=50)
    client = Client(cluster)
    killer = BusyWorkerKiller(client)
    try:
        t0 = time.perf_counter()
        first = run_batch(manifest, client=client, on_result=killer)
        seconds = time.perf_counter() - t0
        again = run_batch(manifest, client=client)
    finally:
        client.close()
        cluster.close()
    present = 0
    for job in load_jobs(manifest):
        if job.kind == "shot-chunk" and Path(job.output).is_file():
            layer = Sdf.Layer.FindOrOpen(job.output)
            present += len(layer.ListTimeSamplesForPath("/World/large.points"))
    root = Path(folder) / "batch_out" / "shot.usdc"
    return {"frames": frames, "workers": 2, "killed_workers": len(killer.killed),
            "succeeded": first.succeeded, "failed": first.failed, "seconds": seconds,
            "frames_present": present, "root_written": root.is_file(),
            "rerun_succeeded": again.succeeded, "rerun_skipped": again.skipped,
            "rerun_seconds": again.seconds}


def bench_shots(rig_path, points, faces, folder, repeat=2, console=None, log=None):
    """Section 9 (see the module docstring); returns a JSON-ready dict."""
    say = (lambda text: log(console, text)) if log is not None else (lambda text: None)
    folder = Path(folder) / "shots"
    folder.mkdir(parents=True, exist_ok=True)
    stage = folder / "shot_stage.usdc"
    n = shot_stage(stage, points, faces)
    plain = folder / "shot_stage_plain.usdc"
    shot_stage(plain, points, faces, normals=False)
    controls = keyed_controls(rig_path, stage, folder / "anim.usda", FRAMES_LONG, folder)
    out = {"stage_points": n}
    out["per_frame"] = a = per_frame_cost(rig_path, stage, controls, folder, FRAMES_COST,
                                          repeat)
    say(f"9a. shot of {a['frames']} frames of a {a['points']:,}-point stage with normals, as "
        "clips: "
        f"{1000 * a['per_frame_s']:.0f} ms a frame = {a['ratio']:.2f}x one in-process deform "
        f"of a frame ({1000 * a['one_frame_s']:.0f} ms: MLS + normals + write)")
    cache = folder / "cache"
    short = peak_rss(rig_path, plain, controls, folder / "rss_short.usdc", FRAMES_SHORT, cache)
    long = peak_rss(rig_path, plain, controls, folder / "rss_long.usdc", FRAMES_LONG, cache)
    out["memory"] = {"frames_short": FRAMES_SHORT, "frames_long": FRAMES_LONG,
                     "peak_rss_short_mb": short, "peak_rss_long_mb": long,
                     "ratio": long / short}
    say(f"9b. peak memory of a shot as usdc clips: {FRAMES_SHORT} frames {short:.0f} MB, "
        f"{FRAMES_LONG} frames {long:.0f} MB = {long / short:.3f}x")
    try:
        out["batch"] = c = batch_with_a_killed_worker(rig_path, plain, controls, folder,
                                                      BATCH_FRAMES)
        say(f"9c. {c['frames']}-frame shot on {c['workers']} Dask workers, {c['killed_workers']} "
            f"killed: {c['frames_present']} frames present, {c['failed']} failed jobs, "
            f"{c['seconds']:.1f} s; rerun: {c['rerun_succeeded']} jobs run, "
            f"{c['rerun_skipped']} up to date ({c['rerun_seconds']:.1f} s)")
    except ImportError as exc:
        out["batch"] = {"skipped": f"needs the 'batch' extra ({exc.name})"}
    return out
