"""The layers are a contract (pyproject.toml, [tool.importlinter]) checked with
import-linter on the installed package layout: neuralmls/ holding runtime/, training/
and exporters/ as setuptools maps them (the editable install's finder hides them from a
file-system walk, so the sources are copied into that layout first)."""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter (the dev extra) is "
                                "not installed")


def _installed_layout(dst):
    """Copy every package folder of pyproject's package-dir to where it is installed."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, folder in sorted(config["package-dir"].items()):
        target = dst.joinpath(*package.split("."))
        shutil.copytree(ROOT / folder, target, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "data", *(
                            [f for f in ("runtime", "training", "exporters")]
                            if package == "neuralmls" else [])))
    return dst


def _lint(tree):
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run([str(LINT), "--config", str(ROOT / "pyproject.toml"),
                           "--no-cache"], cwd=tree, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_import_contracts_hold(tmp_path):
    proc = _lint(_installed_layout(tmp_path / "src"))
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("neuralmls/runtime/mls.py", "import neuralmls.cli", "Layers point down"),
    ("neuralmls/training/weightnet.py", "import neuralmls.runtime.errors", "Training imports"),
    ("neuralmls/exporters/onnx_graph.py", "import neuralmls.runtime.rig", "Exporters use only"),
    ("neuralmls/runtime/deform.py", "import torch", "The runtime never imports"),
    ("neuralmls/runtime/normals.py", "import scipy", "The runtime never imports"),
    # the exporters' allow-list: a runtime module not on it (bounded_read is harmless) breaks it
    ("neuralmls/exporters/onnx_graph.py", "import neuralmls.runtime.bounded_read",
     "Exporters use only"),
    # the formats' allow-list: a runtime module not on it breaks it, in any room
    ("neuralmls/runtime/formats/obj/format.py", "import neuralmls.runtime.signature",
     "Formats import only"),
    ("neuralmls/runtime/formats/text_io.py", "import neuralmls.runtime.graph_check",
     "Formats import only"),
    ("neuralmls/runtime/formats/gltf/scene.py", "import neuralmls.runtime.engines",
     "Formats never import the rig"),
    ("neuralmls/runtime/formats/usd/stage.py", "import neuralmls.runtime.rig",
     "Formats never import the rig"),
    ("neuralmls/runtime/mls.py", "import neuralmls.runtime.rig_format", "The maths imports no"),
    ("neuralmls/runtime/piecewise.py", "import neuralmls.runtime.formats", "The maths imports no"),
])
def test_an_upward_import_breaks_a_contract(tmp_path, module, line, contract):
    tree = _installed_layout(tmp_path / "src")
    path = tree / module
    path.write_text(path.read_text() + f"\n{line}  # noqa\n")
    proc = _lint(tree)
    assert proc.returncode != 0
    assert f"{contract}" in proc.stdout and "BROKEN" in proc.stdout
