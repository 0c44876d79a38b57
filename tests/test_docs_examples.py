"""The documentation's examples run as printed: every ```python block of README.md and
docs/*.md, each alone in a fresh interpreter (the venv's) in an empty folder; and the
command-line examples name their files consistently."""

import re
import subprocess
import sys

import pytest

from conftest import ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks():
    """(label, code) of every ```python block, in document order."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        for match in PYTHON_BLOCK.finditer(text):
            line = text.count("\n", 0, match.start()) + 1
            found.append((f"{doc.name}:{line}", match.group(1)))
    return found


def test_the_docs_hold_python_examples():
    assert len(python_blocks()) >= 2


# README's "Using a rig without this package" example (and docs/portable.md's Node one) use
# onnxruntime and numpy only, so they cannot make their own export: tests/test_portable.py
# runs them as printed in a folder holding one (teapot_portable/ and points.f32).
PORTABLE_SECTION = "## Using a rig without this package"


def _in_portable_section(label):
    doc, line = label.split(":")
    if doc != "README.md":
        return False
    text = (ROOT / "README.md").read_text()
    start = text.find(PORTABLE_SECTION)
    end = text.find("\n## ", start + 1)
    before = text.count("\n", 0, start) + 1
    after = text.count("\n", 0, end) + 1 if end >= 0 else float("inf")
    return start >= 0 and before <= int(line) <= after


@pytest.mark.parametrize("label,code", python_blocks(), ids=[b[0] for b in python_blocks()])
def test_python_example_runs_as_printed(label, code, tmp_path):
    if _in_portable_section(label):
        assert "portable.json" in code
        pytest.skip("run as printed, in a folder with an export, by tests/test_portable.py")
    if "neuralmls.training" in code or "train_rig" in code:
        pytest.importorskip("torch")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"{label} failed:\n{proc.stderr[-3000:]}"


def _command_blocks(text):
    return re.findall(r"^```\n(.*?)^```", text, re.S | re.M)


def test_cli_examples_deform_the_asset_they_trained_on():
    """In each example block of README and docs/, a rig trained on ASSET deforms that same
    path (README's USD example once trained on sedan/asset/sedanFullAsset.usda and deformed
    sedanFullAsset.usda); a block may go on from an earlier one of its page (its rigs)."""
    checked = 0
    for doc in DOCS:
        checked += _check_trained_assets(doc.read_text())
    assert checked >= 3


def _check_trained_assets(text):
    checked = 0
    trained = {}
    for block in _command_blocks(text):
        lines = block.replace("\\\n", " ").splitlines()
        for ln in lines:
            words = ln.split()
            if words[:2] == ["neuralmls", "train"] and "-o" in words:
                trained[words[words.index("-o") + 1]] = words[2]
            elif words[:2] == ["neuralmls", "deform"] and len(words) > 3 and words[2] in trained:
                assert words[3] == trained[words[2]], ln
                checked += 1
    return checked


def test_paper_the_deformation_is_told_from_paper_the_objective():
    """`:paper` (the shared shapes' deformation named paper) is said to be a deformation's
    name wherever an example uses it, and --objective paper is said to be unrelated, on
    every page that uses it (docs/cli.md, where the examples' names are explained, does)."""
    using = [doc for doc in DOCS if re.search(r":paper\b", doc.read_text())]
    assert ROOT / "docs" / "cli.md" in using
    for doc in using:
        text = doc.read_text()
        flat = " ".join(text.split())
        assert "the shared shapes' deformation named `paper`" in flat, doc.name
        assert "not the `paper` objective" in flat, doc.name
        for match in re.finditer(r":paper\b", text):
            near = " ".join(text[max(0, match.start() - 900):match.end() + 900].split())
            assert "deformation named `paper`" in near, text[match.start() - 80:match.end() + 80]
