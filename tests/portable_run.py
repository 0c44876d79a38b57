"""Run exported portable graphs (neuralmls export) with nothing but onnxruntime and numpy.

usage: python portable_run.py EXPORT_DIR JOB.json

JOB.json: {"points": "points.f32" (raw little-endian float32 xyz), "runs": [{"graph":
"deform_rigid" | "mls_rigid" | ..., "targets": [k*3 numbers], "temperature": T,
"out": "deformed.f32", "linear": "linear.f32"}]}. An ``mls_*`` graph gets the logits
of weights.onnx, computed once, as a host that poses an asset many times would. Points
go in chunks of the export's ``chunk_points``. Prints the modules it loaded beyond the
standard library's onnxruntime and numpy (none expected) as JSON.
"""

import json
import os
import sys

import numpy as np
import onnxruntime as ort


def main(folder, job_path):
    meta = json.load(open(os.path.join(folder, "portable.json")))
    job = json.load(open(job_path))
    base = os.path.dirname(os.path.abspath(job_path))
    points = np.fromfile(os.path.join(base, job["points"]), dtype="<f4").reshape(-1, 3)
    chunk = int(meta["chunk_points"])
    mls_chunk = int(meta["mls_chunk_points"])
    sessions = {}

    def session(key):
        if key not in sessions:
            sessions[key] = ort.InferenceSession(os.path.join(folder, meta["graphs"][key]["file"]),
                                                 providers=["CPUExecutionProvider"])
        return sessions[key]

    logits = None
    for run in job["runs"]:
        targets = np.asarray(run["targets"], dtype=np.float32).reshape(-1, 3)
        t = np.array(run["temperature"], dtype=np.float32)
        if run["graph"].startswith("mls_") and logits is None:
            logits = np.concatenate([session("weights").run(["logits"], {
                "points": points[i:i + chunk], "temperature": np.array(1.0, np.float32)})[0]
                for i in range(0, len(points), chunk)])
        out = np.empty((len(points), 3), np.float32)
        lin = np.empty((len(points), 3, 3), np.float32)
        step = mls_chunk if run["graph"].startswith("mls_") else chunk
        for i in range(0, len(points), step):
            feed = {"points": points[i:i + step], "targets": targets, "temperature": t}
            if run["graph"].startswith("mls_"):
                feed["logits"] = logits[i:i + step]
            out[i:i + step], lin[i:i + step] = session(run["graph"]).run(
                ["deformed", "linear"], feed)
        out.tofile(os.path.join(base, run["out"]))
        lin.tofile(os.path.join(base, run["linear"]))
    ours = sorted(m for m in sys.modules if m.split(".")[0] in ("neuralmls", "torch", "onnx"))
    print(json.dumps(ours))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
