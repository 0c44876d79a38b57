"""``neuralmls bench``: speed measured as ratios within one process on this machine.

1. weight evaluation (onnxruntime, chunked) against numpy's sgemm on the same layer
   shapes, measured in the same run - the practical hardware limit here - and the
   piecewise engine (exact, skips provably linear work) against both;
2. rigid MLS throughput for k = 8, 16, 32, 64, and at k = 10 against a straightforward
   numpy version (batched ``np.linalg.svd``) and the research code's dense torch MLS,
   for the numpy solver and the compiled kernel (the 'fast' extra) separately;
3. end-to-end deformation of a large asset (the bundled teapot, midpoint-subdivided),
   cold (weights computed) and warm (weights cached, new displacements), in memory;
4. the same work through a reference-style implementation that lives only here: torch
   MLP forward + dense MLS with broadcast (N, k, 3) tensors and ``torch.linalg.svd``;
5. peak resident memory of a 1M-point deform, in a fresh process without torch;
6. optionally (``--int8``) an onnxruntime dynamic int8 quantisation of the weight
   network: speed ratio and error (weights, and deformation relative to the asset's
   bounding-box diagonal);
7. the large asset through files (OBJ, PLY, XYZ, USD; :mod:`neuralmls.bench_files`): a
   fresh ``neuralmls deform`` process cold and warm, its stages and peak memory, against
   Blender's import + export of the same file (or reading and writing its bytes);
8. the portable graphs (``neuralmls export``) under plain onnxruntime on a 1M-point
   asset fed in chunks of PORTABLE_CHUNK points: the composed graph against this
   runtime's in-memory deform with its onnxruntime engine (and with the piecewise engine),
   the MLS-from-logits graph against the numpy MLS solver (and the compiled kernel), with
   each graph's node count and file size;
9. shots (:mod:`neuralmls.bench_shots`): a shot's per-frame cost against one deform of a
   frame, peak memory of a short and a long shot as clips, a batch shot with a killed
   worker and its rerun.
10. ``neuralmls view`` in headless chromium (:mod:`neuralmls.view.bench`; skipped, saying
    why, without chromium or Playwright): the page's own figures (ready from navigation,
    median pose update and temperature change until drawn) for a >= 50k and a >= 120k
    vertex teapot, served (COOP/COEP: wasm threads) and as the static export from a plain
    static server (one wasm thread). Its targets are reported, not asserted.

Timings are the best of ``--repeat`` runs. Nothing here is asserted: the numbers are
printed (``--json`` for tools) and recorded in BENCHMARKS.md.
"""

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from neuralmls.runtime.errors import DependencyError

from .bench_reference import numpy_mls_svd, torch_reference_mls, torch_reference_weights


def _best(fn, repeat):
    best = float("inf")
    result = None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return best, result


def _log(console, text):
    if console is not None:
        console.info(text)


# --------------------------------------------------------------------------- assets
def large_teapot(subdivisions=5):
    """The bundled teapot, midpoint-subdivided ``subdivisions`` times:
    returns (vertices (n, 3), triangles (t, 3)); 5 gives ~1.27M vertices."""
    import trimesh

    from neuralmls.runtime.formats.obj.document import parse_obj
    from .service import demo_paths
    doc = parse_obj(demo_paths()[0])
    v, f = doc.positions, doc.triangles()
    for _ in range(subdivisions):
        v, f = trimesh.remesh.subdivide(v, f)
    return np.asarray(v, dtype=np.float64), np.asarray(f)


def _smooth_weights(points, controls, temperature=0.05):
    d = np.linalg.norm(points[:, None, :] - controls[None], axis=2)
    z = -d / temperature
    z -= z.max(axis=1, keepdims=True)
    w = np.exp(z)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


# --------------------------------------------------------------------------- sections
def bench_weights(rig, points, repeat, console):
    """onnxruntime weights vs numpy sgemm on the same layer shapes."""
    import onnxruntime as ort  # noqa: F401  (the rig already holds a session)
    k = rig.k
    flops_per_point = 2.0 * (3 * 1024 + 1024 * 1024 + 1024 * k)
    rng = np.random.default_rng(0)
    w0 = rng.standard_normal((1024, 3), dtype=np.float32)
    w1 = rng.standard_normal((1024, 1024), dtype=np.float32) / 32
    w2 = rng.standard_normal((k, 1024), dtype=np.float32) / 32
    rows = 8192
    x = points[:rows].astype(np.float32)

    def numpy_chain():
        h = np.maximum(x @ w0.T, 0)
        h = np.maximum(h @ w1.T, 0)
        return h @ w2.T

    t_np, _ = _best(numpy_chain, repeat + 1)
    sgemm = flops_per_point * rows / t_np
    chunks = {}
    sample = points[: min(len(points), 200_000)]
    ort_engine = rig.engine_named("onnxruntime")
    for chunk in (512, 1024, 2048, 4096, 8192):
        ort_engine.chunk_size = chunk
        t, _ = _best(lambda: rig.logits(sample, engine="onnxruntime"), repeat)
        chunks[chunk] = flops_per_point * len(sample) / t
    best_chunk = max(chunks, key=chunks.get)
    ort_engine.chunk_size = best_chunk
    result = {
        "points": len(sample), "k": k, "flops_per_point": flops_per_point,
        "numpy_sgemm_gflops": sgemm / 1e9,
        "onnxruntime_gflops_by_chunk": {str(c): g / 1e9 for c, g in chunks.items()},
        "best_chunk": best_chunk,
        "onnxruntime_points_per_s": chunks[best_chunk] / flops_per_point,
        "ratio_to_sgemm": chunks[best_chunk] / sgemm,
    }
    line = (f"1. weights: onnxruntime {chunks[best_chunk] / 1e9:.0f} GFLOP/s "
            f"({result['onnxruntime_points_per_s']:,.0f} points/s, chunk {best_chunk}) vs "
            f"numpy sgemm {sgemm / 1e9:.0f} GFLOP/s -> {result['ratio_to_sgemm']:.2f}x")
    pw_engine = rig.engine_named("piecewise")
    if pw_engine is not None:
        pw = pw_engine.mlp
        ref = rig.logits(sample, engine="onnxruntime")
        pw.stats = dict.fromkeys(pw.stats, 0)
        t_pw, got = _best(lambda: rig.logits(sample, engine="piecewise"), repeat)
        boxes = max(1, pw.stats["boxes"])
        result["piecewise"] = {
            "points_per_s": len(sample) / t_pw,
            "dense_equivalent_gflops": flops_per_point * len(sample) / t_pw / 1e9,
            "ratio_to_sgemm": flops_per_point * len(sample) / t_pw / sgemm,
            "ratio_to_onnxruntime": len(sample) / t_pw / result["onnxruntime_points_per_s"],
            "crossing_units_per_box": pw.stats["crossing_units"] / boxes,
            "dense_boxes": pw.stats["dense_boxes"] / max(1, repeat),
            "max_abs_logit_difference": float(np.abs(got - ref).max()),
        }
        r = result["piecewise"]
        line += (f"; piecewise engine {r['points_per_s']:,.0f} points/s = "
                 f"{r['ratio_to_onnxruntime']:.1f}x onnxruntime ({r['ratio_to_sgemm']:.1f}x the "
                 f"dense sgemm limit; {r['crossing_units_per_box']:.0f} of 1024 units per box; "
                 f"max |Δlogit| {r['max_abs_logit_difference']:.1e})")
    _log(console, line)
    return result


def bench_mls(torch, repeat, console, n=200_000):
    """Rigid MLS throughput: the numpy solver and (if numba is there) the compiled kernel."""
    from neuralmls.runtime import mls, mls_kernel
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, size=(n, 3))
    t0 = time.perf_counter()
    compiled = mls_kernel.kernel() is not None
    if compiled:  # first use in this process: numba import + the cached (or new) machine code
        mls.rigid(x[:10], np.full((10, 4), 0.25), x[:4], x[:4], solver="compiled")
    load_s = time.perf_counter() - t0
    backends = ("numpy", "compiled") if compiled else ("numpy",)
    out = {"points": n, "compiled_kernel": mls_kernel.status(),
           "compiled_first_use_s": load_s if compiled else None, "by_backend": {}}
    k = 10
    p = rng.uniform(-1, 1, size=(k, 3))
    q = p + rng.normal(scale=0.1, size=p.shape)
    w = _smooth_weights(x, p)
    t_np, ref = _best(lambda: numpy_mls_svd(x, w.astype(np.float64), p, q), repeat)
    t_torch = _best(lambda: torch_reference_mls(torch, x, w, p, q), repeat)[0] if torch else None
    out.update({"numpy_svd_points_per_s": n / t_np,
                "torch_reference_points_per_s": n / t_torch if t_torch else None})
    line = "2. rigid MLS"
    for name in backends:
        by_k = {}
        for kk in (8, 16, 32, 64):
            pk = rng.uniform(-1, 1, size=(kk, 3))
            qk = pk + rng.normal(scale=0.1, size=pk.shape)
            wk = _smooth_weights(x, pk)
            by_k[str(kk)] = n / _best(lambda p=pk, q=qk, w=wk, s=name: mls.rigid(x, w, p, q, solver=s),
                                      repeat)[0]
        t_ours, ours = _best(lambda s=name: mls.rigid(x, w, p, q, solver=s), repeat)
        r = {"points_per_s_by_k": by_k, "k10_points_per_s": n / t_ours,
             "ratio_to_numpy_svd": t_np / t_ours,
             "max_abs_difference_to_numpy_svd": float(np.abs(ours - ref).max())}
        if t_torch:
            r["ratio_to_torch_reference"] = t_torch / t_ours
        out["by_backend"][name] = r
        line += (f"\n   {name}: k=8/16/32/64: " + ", ".join(f"{v / 1e6:.2f}M" for v in by_k.values())
                 + f" points/s; k=10: {n / t_ours / 1e6:.2f}M/s = {t_np / t_ours:.1f}x numpy+svd"
                 + (f", {t_torch / t_ours:.1f}x torch reference" if t_torch else ""))
    if compiled:
        line += f"\n   compiled kernel's first use in a process: {load_s:.2f} s"
    _log(console, line)
    return out


def bench_end_to_end(rig, torch, points, faces, tmp, repeat, console, manifest, model_bytes):
    from neuralmls.runtime import Rig, WeightCache
    rng = np.random.default_rng(2)
    n = len(points)
    t = rig.default_temperature
    offsets = [rng.normal(scale=0.02, size=(rig.k, 3)) for _ in range(4)]
    rig.cache = WeightCache(max_bytes=4 << 30)

    def cold(r=rig):
        rig.cache.clear()
        return r.deform(points, rig.control_points + offsets[0], temperature=t)

    pw_engine = rig.engine_named("piecewise")
    if pw_engine is not None:
        pw_engine.mlp.stats = dict.fromkeys(pw_engine.mlp.stats, 0)
    t_cold, out_cold = _best(cold, 1)
    engine = rig.engine
    pw_stats = dict(pw_engine.mlp.stats) if pw_engine is not None else None
    t_cold_ort = None
    if engine != "onnxruntime":
        ort_rig = Rig(manifest, model_bytes, path=rig.path, cache=rig.cache, engine="onnxruntime")
        t_cold_ort, _ = _best(lambda: cold(ort_rig), 1)
    i = iter(range(1, 1000))
    t_warm, _ = _best(lambda: rig.deform(points, rig.control_points + offsets[next(i) % 4],
                                         temperature=t), repeat + 1)
    result = {"points": n, "engine": engine, "cold_s": t_cold, "cold_onnxruntime_s": t_cold_ort,
              "warm_s": t_warm, "warm_speedup": t_cold / t_warm}
    if pw_stats and pw_stats["boxes"]:
        result["piecewise_crossing_units_per_box"] = pw_stats["crossing_units"] / pw_stats["boxes"]
        result["piecewise_boxes"] = pw_stats["boxes"]
    line = (f"3. end-to-end ({n:,} points, in memory): cold {t_cold:.2f} s ({engine} engine"
            + (f"; {t_cold_ort:.2f} s with onnxruntime" if t_cold_ort else "")
            + f"), warm {t_warm:.3f} s -> warm {t_cold / t_warm:.0f}x faster")
    _log(console, line)
    if torch is not None:
        def reference():
            w = torch_reference_weights(torch, manifest, model_bytes, points, t, rig=rig)
            return torch_reference_mls(torch, points, w, rig.control_points,
                                       rig.control_points + offsets[0])
        t_ref, out_ref = _best(reference, 1)
        if t_cold_ort:
            result["cold_onnxruntime_speedup_vs_reference"] = t_ref / t_cold_ort
        result.update({"reference_s": t_ref, "cold_speedup_vs_reference": t_ref / t_cold,
                       "warm_speedup_vs_reference": t_ref / t_warm,
                       "max_abs_difference_to_reference": float(np.abs(out_ref - out_cold).max())})
        _log(console, f"4. reference (torch MLP + dense torch MLS): {t_ref:.2f} s -> ours cold "
                      f"{t_ref / t_cold:.1f}x, warm {t_ref / t_warm:.0f}x faster")
    return result


PORTABLE_CHUNK = 4096  # points per run of the composed graph (README's examples feed the same)
PORTABLE_MLS_CHUNK = 16384  # points per run of the MLS-from-logits graph (portable.json says so)


def _run_chunked(session, feed, points, chunk=PORTABLE_CHUNK, logits=None):
    out = np.empty((len(points), 3), dtype=np.float32)
    for lo in range(0, len(points), chunk):
        part = dict(feed, points=points[lo:lo + chunk])
        if logits is not None:
            part["logits"] = logits[lo:lo + chunk]
        out[lo:lo + chunk] = session.run(["deformed"], part)[0]
    return out


def bench_portable(rig_path, points, repeat, console, tmp, n=1_000_000):
    """The exported graphs under onnxruntime against the runtime (section 8)."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        _log(console, "8. portable graphs: skipped (needs onnx, the 'train' extra)")
        return None
    import onnxruntime as ort

    from neuralmls.exporters.portable import export_portable
    from neuralmls.runtime import Rig, mls
    pts = np.ascontiguousarray(points[:n], dtype=np.float32)
    x = pts.astype(np.float64)
    rig_ort = Rig.load(rig_path, cache=False, engine="onnxruntime")
    rig_auto = Rig.load(rig_path, cache=False)
    folder = Path(tmp) / "portable"
    meta = export_portable(rig_path, folder, anchors=rig_ort.anchor_logits, modes=("rigid",))
    rng = np.random.default_rng(3)
    q = rig_ort.control_points + rng.normal(scale=0.02, size=(rig_ort.k, 3))
    t = rig_ort.default_temperature
    opts = ort.SessionOptions()
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sessions = {key: ort.InferenceSession(str(folder / g["file"]), sess_options=opts,
                                          providers=["CPUExecutionProvider"])
                for key, g in meta["graphs"].items()}
    feed = {"targets": q.astype(np.float32), "temperature": np.array(t, dtype=np.float32)}
    t_comp, out = _best(lambda: _run_chunked(sessions["deform_rigid"], feed, pts), repeat)
    t_ort, ref = _best(lambda: rig_ort.deform(x, q, temperature=t), repeat)
    t_auto, _ = _best(lambda: rig_auto.deform(x, q, temperature=t), repeat)
    logits = rig_ort.logits(x)
    weights = rig_ort.weights_from_logits(x, logits, t)
    t_mls, out_mls = _best(lambda: _run_chunked(sessions["mls_rigid"], feed, pts,
                                                PORTABLE_MLS_CHUNK, logits=logits), repeat)
    t_np, ref_mls = _best(lambda: mls.rigid(x, weights, rig_ort.control_points, q,
                                            solver="numpy"), repeat)
    t_kernel = None
    if mls.backend(len(x)).startswith("compiled"):
        t_kernel, _ = _best(lambda: mls.rigid(x, weights, rig_ort.control_points, q,
                                              solver="compiled"), repeat)
    diag = float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))
    graphs = {key: {"nodes": g["nodes"], "bytes": g["bytes"]} for key, g in meta["graphs"].items()}
    result = {
        "points": len(pts), "chunk": PORTABLE_CHUNK, "mls_chunk": PORTABLE_MLS_CHUNK,
        "graphs": graphs,
        "composed_s": t_comp, "runtime_onnxruntime_s": t_ort, "runtime_default_s": t_auto,
        "runtime_default_engine": rig_auto.engine,
        "composed_over_runtime_onnxruntime": t_comp / t_ort,
        "composed_over_runtime_default": t_comp / t_auto,
        "mls_graph_s": t_mls, "numpy_mls_s": t_np, "compiled_mls_s": t_kernel,
        "mls_graph_over_numpy": t_mls / t_np,
        "max_difference_over_diagonal": float(np.linalg.norm(out - ref, axis=1).max()) / diag,
        "mls_max_difference_over_diagonal":
            float(np.linalg.norm(out_mls - ref_mls, axis=1).max()) / diag,
    }
    g = graphs
    _log(console, f"8. portable graphs ({len(pts):,} points in chunks of {PORTABLE_CHUNK}, "
                  f"MLS graph {PORTABLE_MLS_CHUNK}; plain onnxruntime): composed deform_rigid "
                  f"({g['deform_rigid']['nodes']} nodes, {g['deform_rigid']['bytes'] / 1e6:.1f} MB) "
                  f"{t_comp:.2f} s vs this "
                  f"runtime with onnxruntime {t_ort:.2f} s -> {t_comp / t_ort:.2f}x (with its "
                  f"default {rig_auto.engine} engine {t_auto:.2f} s -> {t_comp / t_auto:.1f}x); "
                  f"mls_rigid ({g['mls_rigid']['nodes']} nodes, "
                  f"{g['mls_rigid']['bytes'] / 1e3:.0f} kB) {t_mls:.2f} s vs numpy MLS "
                  f"{t_np:.2f} s -> {t_mls / t_np:.2f}x"
                  + (f" (compiled kernel {t_kernel:.2f} s)" if t_kernel else "")
                  + f"; max difference {result['max_difference_over_diagonal']:.1e} of the "
                  "diagonal")
    return result


def bench_memory(rig_path, n, console):
    """Peak RSS of a fresh process that deforms n points (runtime only, no torch)."""
    # VmHWM, not getrusage: ru_maxrss survives exec and would report the parent's peak.
    code = f"""
import sys, numpy as np
from neuralmls.runtime import Rig, tune_allocator
tune_allocator()  # as the CLI does
rig = Rig.load({str(rig_path)!r})
rng = np.random.default_rng(0)
lo, hi = rig.control_points.min(0), rig.control_points.max(0)
pts = rng.uniform(lo, hi, size=({n}, 3))
out = rig.deform(pts, rig.control_points + 0.01)
assert out.shape == ({n}, 3) and "torch" not in sys.modules
print([ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")][0])
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"}
    peak_mb = int(proc.stdout.strip().splitlines()[-1]) / 1024
    _log(console, f"5. memory: deforming {n:,} points peaks at {peak_mb:.0f} MB resident")
    return {"points": n, "peak_rss_mb": peak_mb}


def bench_int8(rig_path, points, reference_s, tmp, console):
    """Quantise the rig (recording its error, see neuralmls.quantize) and time a cold
    end-to-end deform with it."""
    try:
        from .quantize import quantize_rig
    except ImportError:
        return {"skipped": "quantisation needs onnx (the 'train' extra)"}
    from neuralmls.runtime import Rig, WeightCache
    q_path = Path(tmp) / "int8.rig"
    figures = quantize_rig(rig_path, q_path)
    q_rig = Rig.load(q_path, cache=WeightCache(max_bytes=4 << 30))
    offsets = np.random.default_rng(4).normal(scale=0.02, size=(q_rig.k, 3))
    t_cold, _ = _best(lambda: q_rig.deform(points, q_rig.control_points + offsets), 1)
    result = dict(figures, cold_s=t_cold)
    line = (f"6. int8 rig: weights {figures['speedup']:.2f}x faster, max |Δw| "
            f"{figures['max_abs_weight_difference']:.3f}, max deformation difference "
            f"{100 * figures['max_deformation_difference_over_bbox_diagonal']:.3f}% of the "
            f"bounding-box diagonal; end-to-end cold {t_cold:.2f} s")
    if reference_s:
        result["cold_speedup_vs_reference"] = reference_s / t_cold
        line += f" = {reference_s / t_cold:.1f}x the reference"
    _log(console, line)
    return result


def run_bench(rig_path=None, subdivisions=5, repeat=2, memory_points=1_000_000, int8=False,
              console=None, files=("obj", "ply", "xyz", "usd"), anchor="auto",
              portable_points=1_000_000, shot_subdivisions=3,
              view_points=(50_000, 120_000)):
    """Run every section; returns a JSON-ready dict."""
    try:
        import torch
        torch.set_num_threads(len(os.sched_getaffinity(0)))
    except ImportError:
        torch = None
    from neuralmls.runtime.rig_format import read_rig
    from neuralmls.runtime import Rig

    from .service import compiled_kernels
    with tempfile.TemporaryDirectory() as tmp:
        if rig_path is None:
            if torch is None:
                raise DependencyError("bench trains the teapot rig first: it needs the 'train' "
                                      "extra, or pass --rig")
            from .service import demo_paths, train_rig
            rig_path = Path(tmp) / "teapot.rig"
            asset, cps = demo_paths()
            train_rig(asset, cps, rig_path)
        manifest, model_bytes = read_rig(rig_path)
        rig = Rig(manifest, model_bytes, path=rig_path)
        points, faces = large_teapot(subdivisions)
        _log(console, f"NeuralMLS bench on {platform.processor() or platform.machine()}, "
                      f"{len(os.sched_getaffinity(0))} cores; large asset: teapot subdivided "
                      f"{subdivisions}x = {len(points):,} points, k = {rig.k}")
        report = {
            "machine": {"cpu": _cpu_name(), "cores": len(os.sched_getaffinity(0)),
                        "python": platform.python_version(), "numpy": np.__version__,
                        "onnxruntime": __import__("onnxruntime").__version__,
                        "torch": getattr(torch, "__version__", None),
                        "numba": _version("numba")},
            "weights": bench_weights(rig, points, repeat, console),
            "mls": bench_mls(torch, repeat, console),
            "end_to_end": bench_end_to_end(rig, torch, points, faces, tmp, repeat, console,
                                           manifest, model_bytes),
            "memory": bench_memory(rig_path, memory_points, console) if memory_points else None,
        }
        if files:
            from .bench_files import bench_files
            _log(console, f"7. through files ({len(points):,} points; a fresh process per "
                          "deform, cold then warm; ratio = deform / anchor)")
            report["files"] = bench_files(rig_path, points, faces, tmp, console=console,
                                          log=_log, formats=files, anchor=anchor)
        if portable_points:
            report["portable"] = bench_portable(rig_path, points, repeat, console, tmp,
                                                n=portable_points)
        if shot_subdivisions:
            from .bench_shots import bench_shots
            shot_points, shot_faces = large_teapot(shot_subdivisions)
            report["shots"] = bench_shots(rig_path, shot_points, shot_faces, tmp, repeat,
                                          console, _log)
        if view_points:
            from .view.bench import bench_view
            report["view"] = bench_view(rig_path, console=console, log=_log, sizes=view_points)
        if int8:
            report["int8"] = bench_int8(rig_path, points, report["end_to_end"].get("reference_s"),
                                        tmp, console)
    # last, so the MLS section still measures the compiled kernel's first use in a process
    report["machine"]["compiled_kernels"] = kernels = compiled_kernels()
    _log(console, "compiled kernels: " + "; ".join(
        f"{k['name']} {'active' if k['active'] else 'off'} ({k['status']})" for k in kernels))
    return report


def _version(dist):
    from importlib import metadata
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
