"""What importing the runtime costs: a DCC plug-in (the Blender add-on) imports
``neuralmls.runtime`` for Rig and mls; onnxruntime and the optional packages come only
when they are used."""

import subprocess
import sys

CODE = """
import sys
import neuralmls.runtime
from neuralmls.runtime import Rig, mls
heavy = ("onnxruntime", "threadpoolctl", "pxr", "trimesh", "tqdm", "numba", "torch", "onnx")
print(sorted(m for m in heavy if m in sys.modules))
rig = Rig.load(sys.argv[1], cache=None)
print("onnxruntime" in sys.modules)
"""


def test_runtime_imports_onnxruntime_only_at_the_first_rig_load(teapot_rig):
    proc = subprocess.run([sys.executable, "-c", CODE, str(teapot_rig)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    before, after = proc.stdout.split("\n")[:2]
    assert before == "[]"
    assert after == "True"
