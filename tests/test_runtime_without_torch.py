"""The runtime works where torch (and onnx, and numba) cannot be imported at all."""

import json
import subprocess
import sys
import textwrap

BLOCK = textwrap.dedent("""
    import sys
    class _NoTorch:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "onnx", "numba"):
                raise ImportError(f"No module named {name!r} (blocked by test)")
            return None
    sys.meta_path.insert(0, _NoTorch())
""")


def _run(code):
    return subprocess.run([sys.executable, "-c", BLOCK + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=300)


def test_runtime_api_and_cli_without_torch(teapot_rig, teapot_paths, tmp_path):
    out = tmp_path / "o.obj"
    code = f"""
        import json, sys
        import numpy as np
        from neuralmls.runtime import Rig, mls, deform_obj
        from neuralmls.cli import main
        rig = Rig.load({str(teapot_rig)!r})
        pts = np.array([[0.0, 0.1, 0.0], [0.1, 0.1, 0.1]])
        w = rig.weights(pts, temperature=1.0)
        out = rig.deform(pts, {{"spout_tip": (0.0, 0.2, -0.3)}})
        # the piecewise engine reads the ONNX parameters without the onnx package
        pw = Rig.load({str(teapot_rig)!r}, engine="piecewise", cache=None)
        big = np.random.default_rng(0).uniform(-0.5, 0.5, (5000, 3))
        pw_err = float(np.abs(pw.logits(big) - rig.logits(big)).max())
        engine = pw.engine
        many = np.random.default_rng(1).uniform(-0.5, 0.5, (120_000, 3))
        wm = np.full((len(many), rig.k), 1.0 / rig.k)
        moved = mls.rigid(many, wm, rig.control_points, rig.control_points + 0.01)
        solver = mls.backend()
        rc = main(["deform", {str(teapot_rig)!r}, {str(teapot_paths[0])!r}, "-d",
                   {str(teapot_paths[1]) + ':tall_lid'!r}, "-o", {str(out)!r}, "-q"])
        rc2 = main(["train", {str(teapot_paths[0])!r}, "-c", {str(teapot_paths[1])!r}, "-o", "x.rig"])
        print(json.dumps({{"rc": rc, "rc_train": rc2, "sum": float(w.sum()), "pw_err": pw_err,
                          "engine": engine, "solver": solver,
                          "moved": float(np.abs(moved - many - 0.01).max()),
                          "torch": "torch" in sys.modules, "shape": list(out.shape)}}))
    """
    proc = _run(code)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["rc"] == 0 and out.exists()
    assert abs(res["sum"] - 2.0) < 1e-5 and res["shape"] == [2, 3]
    assert res["torch"] is False
    assert res["engine"] == "piecewise" and res["pw_err"] < 1e-3
    assert res["solver"].startswith("numpy (numba not installed") and res["moved"] < 1e-9
    assert res["rc_train"] == 8  # DependencyError: a clear message, not a crash
    assert "needs the 'train' extra" in proc.stderr


def test_runtime_modules_never_import_torch():
    proc = _run("""
        import sys
        import neuralmls.runtime, neuralmls.runtime.formats.usd, neuralmls.runtime.deform, neuralmls.service
        import neuralmls.cli
        print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx', 'numba')))
    """)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
