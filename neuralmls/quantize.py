"""An int8 variant of a rig: onnxruntime dynamic quantisation of the weight network.

The quantised rig is offered only together with its measured cost: the speed ratio and
the errors (max |Δweight| and max deformation difference relative to the bounding-box
diagonal) are measured when it is made, on the control points and random points in the
rig's normalisation box, with a random displacement of every control point by 5 % of
the box. They are recorded in the manifest (``model.quantization``) and shown by
``neuralmls inspect``.
"""

import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from neuralmls.runtime.errors import RigError, TrainingError
from neuralmls.runtime.rig_format import read_rig, write_rig


def _best_time(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def quantize_rig(src, dst, n_points=20_000, seed=0, expect_sha256=None):
    """Write an int8 copy of rig ``src`` to ``dst``; returns the measured figures (dict).

    expect_sha256 : optional trusted digest of ``src`` (see :func:`read_rig`)
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from neuralmls.runtime import Rig, mls

    manifest, model_bytes = read_rig(src, expect_sha256=expect_sha256)
    if manifest["model"].get("quantization"):
        raise RigError(f"{src}: is already quantised")
    ref = Rig(manifest, model_bytes, path=src, cache=None)  # the graph is checked first
    with tempfile.TemporaryDirectory() as tmp:
        fp32, int8 = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        fp32.write_bytes(model_bytes)
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # quantize_dynamic logs a pre-processing hint
        try:
            # reduce_range: 7-bit weights. With the full 8-bit range, onnxruntime's u8 x s8
            # MatMulInteger kernels on AVX-512/VNNI CPUs saturate their pairwise 16-bit sums
            # (measured with onnxruntime 1.32: max |dweight| 0.46 instead of 0.035).
            quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8, reduce_range=True)
        except Exception as exc:  # onnxruntime.quantization raises assorted types
            raise TrainingError(f"{src}: quantisation failed ({exc})") from None
        finally:
            root.setLevel(level)
        q_bytes = int8.read_bytes()
    quant = Rig(manifest, q_bytes, path=dst, cache=None)
    norm = manifest["normalization"]
    center, scale = np.asarray(norm["center"]), float(norm["scale"])
    rng = np.random.default_rng(seed)
    x = np.vstack([ref.control_points, center + rng.uniform(-scale, scale, size=(n_points, 3))])
    t = ref.default_temperature
    w_ref, w_q = ref.weights(x, t), quant.weights(x, t)
    targets = ref.control_points + rng.normal(scale=0.05 * scale, size=ref.control_points.shape)
    d_ref = mls.rigid(x, w_ref, ref.control_points, targets)
    d_q = mls.rigid(x, w_q, ref.control_points, targets)
    diagonal = 2.0 * scale * np.sqrt(3.0)
    figures = {
        "type": "int8-dynamic (onnxruntime.quantization.quantize_dynamic, QInt8 weights, reduced range)",
        "speedup": _best_time(lambda: ref.logits(x, engine="onnxruntime"))
        / _best_time(lambda: quant.logits(x, engine="onnxruntime")),
        "max_abs_weight_difference": float(np.abs(w_ref - w_q).max()),
        "max_deformation_difference_over_bbox_diagonal":
            float(np.linalg.norm(d_ref - d_q, axis=1).max() / diagonal),
        "measured_on": f"{len(x)} points (control points + uniform in the normalisation box), "
                       f"T={t:g}, random 5% displacements",
        "source_model_sha256": manifest["model"]["sha256"],
        "source_rig_sha256": ref.sha256,
    }
    manifest = dict(manifest, model=dict(manifest["model"], quantization=figures))
    write_rig(dst, manifest, q_bytes)
    return figures
