"""Fast paths equal the straightforward ones; the weight cache is correct and invalidates."""

import json
import subprocess
import sys

import numpy as np
import pytest

from neuralmls.bench_reference import numpy_mls_svd
from neuralmls.runtime import Rig, WeightCache, mls
from neuralmls.runtime.rig import SPOT_CHECK_ROWS


@pytest.fixture
def counted(teapot_rig):
    """A rig with its own cache whose network runs are counted."""
    rig = Rig.load(teapot_rig, cache=WeightCache())
    calls = []
    engine = rig.engine_named("onnxruntime")  # the engine of these (< 4096-point) queries
    run = engine.logits

    def counting(points):
        calls.append(len(points))
        return run(points)

    engine.logits = counting
    return rig, calls


def _points(rig, n, seed=0):
    lo, hi = rig.control_points.min(0), rig.control_points.max(0)
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 3))


def test_weights_cached_across_temperatures_and_targets(counted):
    rig, calls = counted
    x = _points(rig, 3000)
    w1 = rig.weights(x, temperature=1.0)
    w2 = rig.weights(x, temperature=0.3)
    rig.deform(x, rig.control_points + 0.01)
    rig.deform(x, rig.control_points - 0.02, temperature=2.0)
    assert calls == [3000]  # one network pass for all of it
    assert rig.cache.hits >= 3 and rig.cache.misses == 1
    np.testing.assert_allclose(w2, rig.weights_from_logits(x, rig.logits(x), 0.3), atol=1e-7)
    assert not np.allclose(w1, w2)


def test_last_weights_are_reused_but_never_shared_or_stale(counted):
    rig, calls = counted
    x = _points(rig, 3000)
    q = rig.control_points + 0.01
    a = rig.deform(x, q, temperature=0.5)
    memo = rig._memo
    assert memo is not None and memo[1] == 0.5 and not memo[3].flags.writeable
    w = rig.weights(x, temperature=0.5)  # a private, writable copy
    assert w.flags.writeable and w is not memo[3]
    w[:] = 0.0
    np.testing.assert_array_equal(rig.deform(x, q, temperature=0.5), a)
    assert rig._memo[3] is memo[3]  # same points and temperature: no new softmax
    rig.deform(x, q, temperature=0.7)
    assert rig._memo[1] == 0.7  # a new temperature replaces it
    rig.cache.clear()  # logits gone: the weights are recomputed, not served from the memo
    np.testing.assert_array_equal(rig.deform(x, q, temperature=0.7), rig.deform(x, q, 0.7))
    assert calls == [3000, 3000]
    y = x.copy()
    y[0] += 0.1  # other points: other weights
    np.testing.assert_allclose(rig.weights(y, 0.7), rig.weights_from_logits(y, rig.logits(y), 0.7),
                               atol=1e-7)
    assert rig._memo[0] != memo[0]  # keyed by the points' hash


def test_cached_weights_equal_graph_weights(teapot_rig):
    """The runtime's softmax over cached logits equals the ONNX graph's own weights output
    (with the rig's lock applied to it: the graph's ``weights`` are the plain softmax)."""
    import onnxruntime as ort
    from neuralmls.runtime.rig_format import read_rig
    rig = Rig.load(teapot_rig, cache=WeightCache())
    _, model = read_rig(teapot_rig)
    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    x = _points(rig, 500).astype(np.float32)
    for t in (0.2, 1.0, 7.0):
        graph = sess.run(["weights"], {"points": x, "temperature": np.array(t, np.float32)})[0]
        locked = rig.weight_lock.apply(x, graph.copy(), t)
        assert np.abs(locked - graph).max() > 1e-3  # the probe reaches into the locks
        np.testing.assert_allclose(rig.weights(x, temperature=t), locked, atol=2e-6)


def test_changed_points_or_rig_never_hit_a_stale_entry(counted, tmp_path, teapot_paths):
    pytest.importorskip("torch")
    rig, calls = counted
    x = _points(rig, 1000)
    rig.weights(x)
    y = x.copy()
    y[17, 1] += 1e-6  # one point moved a little
    rig.weights(y)
    assert calls == [1000, 1000]
    from neuralmls.service import train_rig
    from neuralmls.training import TrainConfig
    other = tmp_path / "other.rig"
    train_rig(teapot_paths[0], teapot_paths[1], other, TrainConfig(seed=7))
    rig2 = Rig.load(other, cache=rig.cache)  # same cache object, different model hash
    assert rig2.model_sha256 != rig.model_sha256
    w_other = rig2.weights(x)
    assert not np.allclose(w_other, rig.weights(x))
    assert len(rig.cache) == 3


def test_disk_cache_survives_processes_and_rejects_tampering(teapot_rig, tmp_path):
    x = _points(Rig.load(teapot_rig, cache=None), 2000)
    first = Rig.load(teapot_rig, cache=WeightCache(directory=tmp_path / "c"))
    w = first.weights(x)
    files = sorted((tmp_path / "c").glob("*.npy"))
    assert len(files) == 1 and json.loads(files[0].with_suffix(".json").read_text())["data_sha256"]
    fresh = Rig.load(teapot_rig, cache=WeightCache(directory=tmp_path / "c"))
    engine = fresh.engine_named("onnxruntime")
    calls, run = [], engine.logits
    engine.logits = lambda pts: calls.append(len(pts)) or run(pts)
    np.testing.assert_array_equal(fresh.weights(x), w)
    assert calls == [SPOT_CHECK_ROWS] and fresh.cache.hits == 1  # only the spot check ran
    data = bytearray(files[0].read_bytes())
    data[-8:] = b"\x00" * 8  # corrupt the stored logits
    files[0].write_bytes(bytes(data))
    again = Rig.load(teapot_rig, cache=WeightCache(directory=tmp_path / "c"))
    np.testing.assert_array_equal(again.weights(x), w)  # recomputed, not the corrupt bytes
    assert again.cache.misses == 1 and "does not match its sha256" in again.cache.take_warnings()[0]


def test_chunked_equals_unchunked(teapot_rig):
    x = _points(Rig.load(teapot_rig, cache=None), 5000)
    small = Rig.load(teapot_rig, cache=None, chunk_size=7)
    big = Rig.load(teapot_rig, cache=None, chunk_size=100_000)
    np.testing.assert_allclose(small.weights(x), big.weights(x), atol=1e-6)
    q = small.control_points + 0.02
    np.testing.assert_allclose(small.deform(x, q), big.deform(x, q), atol=1e-6)


def test_fast_mls_equals_straightforward_versions(teapot_rig):
    rig = Rig.load(teapot_rig, cache=None)
    x = _points(rig, 20000)
    rng = np.random.default_rng(5)
    q = rig.control_points + rng.normal(scale=0.03, size=rig.control_points.shape)
    for t in (0.5, 1.0, 3.0):
        w = rig.weights(x, temperature=t)
        fast = mls.rigid(x, w, rig.control_points, q)
        svd = mls.rigid(x, w, rig.control_points, q, rotation=mls.best_rotation_svd)
        plain = numpy_mls_svd(x, w.astype(np.float64), rig.control_points, q)
        scale = np.ptp(x, axis=0).max()
        np.testing.assert_allclose(fast, svd, atol=1e-7 * scale)
        np.testing.assert_allclose(fast, plain, atol=1e-5 * scale)


def test_cli_cache_dir(teapot_rig, teapot_paths, tmp_path, capsys):
    from neuralmls.cli import main
    args = ["deform", str(teapot_rig), str(teapot_paths[0]), "-d", f"{teapot_paths[1]}:tall_lid",
            "--cache-dir", str(tmp_path / "cache"), "-q"]
    assert main(args + ["-o", str(tmp_path / "a.obj")]) == 0
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1
    assert main(args + ["-o", str(tmp_path / "b.obj"), "-t", "0.4"]) == 0
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1
    assert (tmp_path / "a.obj").read_text() != (tmp_path / "b.obj").read_text()


def test_int8_rig_records_its_measured_error(teapot_rig, tmp_path, capsys):
    pytest.importorskip("onnx")
    from neuralmls.cli import main
    out = tmp_path / "int8.rig"
    assert main(["quantize", str(teapot_rig), "-o", str(out), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["speedup"] > 0 and 0 < figures["max_abs_weight_difference"] < 0.2
    rig = Rig.load(out, cache=None)
    quant = rig.manifest["model"]["quantization"]
    assert quant["max_deformation_difference_over_bbox_diagonal"] < 0.02
    ref = Rig.load(teapot_rig, cache=None)
    x = _points(ref, 2000)
    assert np.abs(rig.weights(x) - ref.weights(x)).max() < 0.2
    assert main(["inspect", str(out)]) == 0
    assert "quantised" in capsys.readouterr().out
    assert main(["quantize", str(out), "-o", str(tmp_path / "twice.rig")]) == 5


def test_bench_command_runs_end_to_end(teapot_rig, tmp_path, capsys):
    """`neuralmls bench` on a small asset: every section reports, ratios are positive."""
    pytest.importorskip("torch")
    from neuralmls.cli import main
    out = tmp_path / "bench.json"
    assert main(["bench", "--rig", str(teapot_rig), "--subdivisions", "2", "--repeat", "1",
                 "--memory-points", "20000", "-o", str(out), "-q"]) == 0
    report = json.loads(out.read_text())
    assert report["weights"]["ratio_to_sgemm"] > 0
    assert report["weights"]["piecewise"]["max_abs_logit_difference"] < 1e-3
    assert report["mls"]["by_backend"]["numpy"]["ratio_to_torch_reference"] > 0
    e2e = report["end_to_end"]
    assert e2e["engine"] == "piecewise" and e2e["warm_s"] > 0 and e2e["cold_s"] > 0  # no timing asserts
    assert e2e["max_abs_difference_to_reference"] < 1e-4
    assert report["memory"]["peak_rss_mb"] > 0
    kernels = {k["name"]: k for k in report["machine"]["compiled_kernels"]}
    assert sorted(kernels) == ["mls", "normals", "obj", "ply", "text", "xyz"]
    assert all(k["active"] == k["status"].startswith("compiled") for k in kernels.values())


def test_a_large_asset_starts_loading_the_mls_kernel(tmp_path):
    """The CLI's prefetch of a large OBJ/.xyz/PLY file starts the compiled MLS kernel in
    the background; a small one starts nothing."""
    pytest.importorskip("numba")
    big = tmp_path / "big.ply"
    with open(big, "wb") as fh:
        fh.truncate(8 << 20)  # sparse: only the size matters to the prefetch
    code = (
        "import sys, threading\n"
        "from neuralmls import service\n"
        "from neuralmls.runtime import compiled, mls_kernel\n"
        f"service.prefetch({str(tmp_path / 'small.ply')!r})\n"
        "assert mls_kernel._compiled is None and threading.active_count() == 1\n"
        "service.prefetch(sys.argv[1])\n"
        "loading = [t.name for t in threading.enumerate() if t.name.startswith('neuralmls')]\n"
        "compiled.wait_for_background()\n"
        "print(loading, mls_kernel._compiled is not None)\n")
    (tmp_path / "small.ply").write_bytes(b"ply\n")
    proc = subprocess.run([sys.executable, "-c", code, str(big)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "['neuralmls-mls-kernel'] True"


def test_engine_timing_waits_for_background_loads(teapot_rig, monkeypatch):
    """A loading thread would skew which engine (and box size) is measured fastest."""
    import threading
    import time
    from neuralmls.runtime import compiled, engines
    rig = Rig.load(teapot_rig, cache=False)
    if rig.engines.named("piecewise") is None:
        pytest.skip("piecewise engine not in use")
    done, seen = threading.Event(), []
    compiled.start_background(lambda: (time.sleep(0.3), done.set()), "neuralmls-test-load")
    patch = engines.dense_patch
    monkeypatch.setattr(engines, "dense_patch", lambda pts: (seen.append(done.is_set()),
                                                             patch(pts))[1])
    rig.engines.measure(np.random.default_rng(0).uniform(-0.3, 0.3, (40_000, 3)))
    assert seen == [True]
