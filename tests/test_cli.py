"""The CLI: the happy path, and one clear line + exit code for every documented mistake."""

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import file_sha, tree_hashes, write_json

from neuralmls.cli import main


@pytest.fixture
def work(tmp_path, teapot_paths):
    """A folder holding a copy of the teapot and its control points."""
    shutil.copy(teapot_paths[0], tmp_path / "teapot.obj")
    shutil.copy(teapot_paths[1], tmp_path / "cp.json")
    return tmp_path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_train_inspect_deform(capsys, work):
    pytest.importorskip("torch")
    code, out, err = run(capsys, "train", work / "teapot.obj", "-c", work / "cp.json",
                         "-o", work / "t.rig", "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["objective"] == "surface" and info["parity_max_abs"] <= 1e-5
    assert 0.1 <= info["default_temperature"] <= 10
    code, out, _ = run(capsys, "inspect", work / "t.rig")
    assert code == 0 and "spout_tip" in out and "format 3" in out and "blend lock radius" in out
    assert "weight engine: piecewise" in out
    code, out, _ = run(capsys, "inspect", work / "t.rig", "--json")
    assert json.loads(out)["control_points"]["names"][0] == "spout_tip"
    code, out, err = run(capsys, "deform", work / "t.rig", work / "teapot.obj",
                         "--deformation", f"{work / 'cp.json'}:long_spout", "-t", "0.5",
                         "--mode", "rigid", "-o", work / "out.obj", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["deformation"] == "long_spout" and rep["temperature"] == 0.5
    assert rep["control_point_error"] < 1e-3 and (work / "out.obj").exists()


@pytest.fixture
def rig_and_inputs(work, teapot_rig):
    shutil.copy(teapot_rig, work / "t.rig")
    return work


def _expect_error(capsys, work, code_expected, match, *argv, output=None):
    before = tree_hashes(work)
    code, out, err = run(capsys, *argv)
    assert code == code_expected, (code, err)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("neuralmls: error:"), err
    assert match in lines[0], lines[0]
    assert "Traceback" not in err
    after = tree_hashes(work)
    assert after == before  # inputs untouched, nothing written
    if output is not None:
        assert not os.path.exists(output)


def _deform(work, *extra, deformation=None, asset=None, output=None):
    return ["deform", work / "t.rig", asset or work / "teapot.obj", "--deformation",
            deformation or f"{work / 'cp.json'}:long_spout", "-o", output or work / "o.obj",
            *extra]


def test_missing_asset(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 3, "asset not found", *_deform(w, asset=w / "nope.obj"))


def test_missing_rig(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 5, "rig not found",
                  "deform", w / "none.rig", w / "teapot.obj", "-d", w / "cp.json", "-o", w / "o.obj")


def test_missing_deformation_file(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 4, "not found", *_deform(w, deformation=str(w / "gone.json")))


def test_malformed_json(capsys, rig_and_inputs):
    w = rig_and_inputs
    (w / "bad.json").write_text('{"control_points": [1, 2,')
    _expect_error(capsys, w, 4, "malformed JSON at line 1", *_deform(w, deformation=str(w / "bad.json")))


def test_unknown_deformation_name(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 4, "no deformation named 'bogus'",
                  *_deform(w, deformation=f"{w / 'cp.json'}:bogus"))


def test_ambiguous_deformation_needs_a_name(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 4, "pick one", *_deform(w, deformation=str(w / "cp.json")))


def test_unknown_control_point_name(capsys, rig_and_inputs):
    w = rig_and_inputs
    write_json(w / "d.json", {"deformations": [{"name": "x", "offsets": {"nose": [0, 1, 0]}}]})
    _expect_error(capsys, w, 4, "unknown control point(s) 'nose'",
                  *_deform(w, deformation=str(w / "d.json")))


def test_deformation_for_a_different_number_of_points(capsys, rig_and_inputs):
    w = rig_and_inputs
    cp = json.loads((w / "cp.json").read_text())
    cp["control_points"] = cp["control_points"][:5]
    cp["deformations"] = [{"name": "a", "offsets": {"spout_tip": [0, 0.1, 0]}}]
    write_json(w / "five.json", cp)
    _expect_error(capsys, w, 4, "defines 5 control points but the rig has 8",
                  *_deform(w, deformation=str(w / "five.json")))
    write_json(w / "list.json", {"name": "l", "targets": [[0, 0, 0]] * 3})
    _expect_error(capsys, w, 4, "lists 3 targets but the rig has 8",
                  *_deform(w, deformation=str(w / "list.json")))


def test_nan_coordinates_in_asset(capsys, rig_and_inputs):
    w = rig_and_inputs
    text = (w / "teapot.obj").read_text().replace("v 0.000000 0.171707 -0.095393",
                                                  "v nan 0.171707 -0.095393", 1)
    (w / "nan.obj").write_text(text)
    _expect_error(capsys, w, 3, "is not finite", *_deform(w, asset=w / "nan.obj"))


def test_non_finite_numbers_in_deformation(capsys, rig_and_inputs):
    w = rig_and_inputs
    (w / "inf.json").write_text('{"offsets": {"spout_tip": [0, Infinity, 0]}}')
    _expect_error(capsys, w, 4, "non-finite", *_deform(w, deformation=str(w / "inf.json")))
    (w / "big.json").write_text('{"offsets": {"spout_tip": [0, 1e999, 0]}}')
    _expect_error(capsys, w, 4, "not finite", *_deform(w, deformation=str(w / "big.json")))


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "abc"])
def test_bad_temperature(capsys, rig_and_inputs, value):
    w = rig_and_inputs
    before = tree_hashes(w)
    code, _, err = run(capsys, *_deform(w, "--temperature", value))
    assert code == 2 and "temperature" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert tree_hashes(w) == before


def test_temperature_api_rejects_non_positive(teapot_rig):
    from neuralmls.runtime import Rig
    rig = Rig.load(teapot_rig)
    for t in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="temperature"):
            rig.weights(rig.control_points, temperature=t)


def test_duplicate_control_points(capsys, work):
    pytest.importorskip("torch")
    cp = json.loads((work / "cp.json").read_text())
    cp["control_points"][1]["position"] = cp["control_points"][0]["position"]
    write_json(work / "dup.json", cp)
    _expect_error(capsys, work, 4, "are at the same position",
                  "train", work / "teapot.obj", "-c", work / "dup.json", "-o", work / "x.rig",
                  output=work / "x.rig")
    cp = json.loads((work / "cp.json").read_text())
    cp["control_points"][1]["name"] = cp["control_points"][0]["name"]
    write_json(work / "dupname.json", cp)
    _expect_error(capsys, work, 4, "duplicate control-point name",
                  "train", work / "teapot.obj", "-c", work / "dupname.json", "-o", work / "x.rig")


def test_rig_hash_mismatch(capsys, rig_and_inputs):
    import zipfile
    w = rig_and_inputs
    with zipfile.ZipFile(w / "t.rig") as zf:
        manifest, model = zf.read("rig.json"), bytearray(zf.read("model.onnx"))
    model[-100] ^= 0xFF
    with zipfile.ZipFile(w / "t.rig", "w") as zf:
        zf.writestr("rig.json", manifest)
        zf.writestr("model.onnx", bytes(model))
    _expect_error(capsys, w, 5, "checksum mismatch", *_deform(w))
    _expect_error(capsys, w, 5, "checksum mismatch", "inspect", w / "t.rig")


def test_fingerprint_mismatch_warns_and_goes_on(capsys, rig_and_inputs):
    w = rig_and_inputs
    lines = (w / "teapot.obj").read_text().splitlines(keepends=True)
    (w / "other.obj").write_text("".join(ln.replace("0.171707", "0.171") for ln in lines))
    src = file_sha(w / "other.obj")
    code, out, err = run(capsys, *_deform(w, asset=w / "other.obj"))
    assert code == 0
    assert "warning:" in err and "does not match the rig's source asset" in err
    assert (w / "o.obj").exists() and file_sha(w / "other.obj") == src


def test_output_never_overwrites_input(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 6, "would overwrite the input", *_deform(w, output=w / "teapot.obj"))


def test_output_folder_missing(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 6, "does not exist", *_deform(w, output=w / "no" / "o.obj"))


def test_unsupported_format(capsys, rig_and_inputs):
    w = rig_and_inputs
    (w / "a.blend").write_text("BLENDER")
    _expect_error(capsys, w, 2, "unsupported asset type", *_deform(w, asset=w / "a.blend",
                                                                   output=w / "o.blend"))


def test_output_format_must_match(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 2, "same format", *_deform(w, output=w / "o.xyz"))


def test_faces_referencing_missing_vertices(capsys, rig_and_inputs):
    w = rig_and_inputs
    (w / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    _expect_error(capsys, w, 3, "refers to vertex 9", *_deform(w, asset=w / "bad.obj"))


def test_cli_subprocess_exit_code_and_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "neuralmls.cli", "deform", str(tmp_path / "a.rig"),
                           str(tmp_path / "a.obj"), "-d", "x.json", "-o", str(tmp_path / "b.obj")],
                          capture_output=True, text=True)
    assert proc.returncode == 5
    assert proc.stderr.strip().startswith("neuralmls: error:") and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_help_explains_every_verb(capsys):
    for verb in ("train", "deform", "inspect", "demo"):
        assert main([verb, "--help"]) == 0
        assert "usage: neuralmls" in capsys.readouterr().out


def test_demo_runs_and_names_its_folder(capsys, tmp_path):
    pytest.importorskip("torch")
    code, out, err = run(capsys, "demo", "-o", tmp_path / "demo", "--temperatures", "0.5,2")
    assert code == 0, err
    objs = sorted((tmp_path / "demo").glob("*.obj"))
    assert len(objs) == 6 and (tmp_path / "demo" / "teapot.rig").exists()
    assert str(tmp_path / "demo") in out
    sharp = np.loadtxt([ln[2:] for ln in (tmp_path / "demo" / "teapot_long_spout_T0.5.obj")
                        .read_text().splitlines() if ln.startswith("v ")])
    smooth = np.loadtxt([ln[2:] for ln in (tmp_path / "demo" / "teapot_long_spout_T2.obj")
                         .read_text().splitlines() if ln.startswith("v ")])
    assert not np.allclose(sharp, smooth)


def test_deformation_file_with_moved_control_points_warns(capsys, rig_and_inputs):
    w = rig_and_inputs
    cp = json.loads((w / "cp.json").read_text())
    cp["control_points"][0]["position"][1] += 0.05
    write_json(w / "moved.json", cp)
    code, _, err = run(capsys, *_deform(w, deformation=f"{w / 'moved.json'}:long_spout"))
    assert code == 0
    assert "control-point positions differ from the rig's" in err and "spout_tip" in err
    code, _, err = run(capsys, *_deform(w, output=w / "o2.obj"))
    assert code == 0 and "differ" not in err


def test_closed_stdout_is_not_an_internal_error(teapot_rig):
    """`neuralmls inspect RIG | head -1`: the reader leaves; no 'internal error' line."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before anything is written
    try:
        proc = subprocess.run([sys.executable, "-m", "neuralmls.cli", "inspect", str(teapot_rig)],
                              stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.returncode == 141, proc.stderr
    assert "internal error" not in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------ messages (issue 26)
def test_misspelled_deformation_name_suggests_the_closest(capsys, rig_and_inputs):
    w = rig_and_inputs
    _expect_error(capsys, w, 4, "no deformation named 'long_spuot'; did you mean 'long_spout'? "
                  "(available: 'long_spout', 'tall_lid', 'wide_body')",
                  *_deform(w, deformation=f"{w / 'cp.json'}:long_spuot"))
    code, _, err = run(capsys, *_deform(w, deformation=f"{w / 'cp.json'}:zzz"))
    assert code == 4 and "did you mean" not in err  # nothing close: no guess


def test_misspelled_control_point_name_suggests_the_closest(capsys, rig_and_inputs):
    w = rig_and_inputs
    write_json(w / "d.json", {"deformations": [{"name": "x", "offsets": {"spout_tpi": [0, 1, 0]}}]})
    _expect_error(capsys, w, 4, "unknown control point(s) 'spout_tpi' in offsets; did you mean "
                  "'spout_tip'?", *_deform(w, deformation=str(w / "d.json")))


def test_known_names_are_listed_in_full_and_sorted(capsys, tmp_path):
    """Every known name (sorted), not the first five; 50 at most, then 'and N more'."""
    from neuralmls.runtime.control_points import LISTED_NAMES, load_deformation
    from neuralmls.runtime.errors import ControlPointError
    names = [f"cp{i:03d}" for i in range(12)][::-1]
    positions = np.arange(36, dtype=float).reshape(12, 3)
    write_json(tmp_path / "d.json", {"name": "x", "offsets": {"nose": [0, 1, 0]}})
    with pytest.raises(ControlPointError) as info:
        load_deformation(str(tmp_path / "d.json"), names, positions)
    assert "(known: " + ", ".join(f"'cp{i:03d}'" for i in range(12)) + ")" in str(info.value)
    many = [f"cp{i:03d}" for i in range(LISTED_NAMES + 7)]
    with pytest.raises(ControlPointError) as info:
        load_deformation(str(tmp_path / "d.json"), many,
                         np.arange(3 * len(many), dtype=float).reshape(-1, 3))
    text = str(info.value)
    assert f"'cp{LISTED_NAMES - 1:03d}' and 7 more)" in text and f"'cp{LISTED_NAMES:03d}'" not in text


def test_argument_errors_have_the_documented_form(capsys, rig_and_inputs):
    """argparse's errors read like every other error: 'neuralmls: error: <verb>: ...', as
    the exit-code section of docs/cli.md shows."""
    from conftest import ROOT
    w = rig_and_inputs
    _expect_error(capsys, w, 2, "neuralmls: error: deform: argument --temperature/-t: ",
                  *_deform(w, "--temperature", "0"))
    page = (ROOT / "docs" / "cli.md").read_text()
    assert "`neuralmls: error: deform: argument --temperature/-t: " in page
    assert "`neuralmls: error: <file>: <problem>`" in page
    code, _, err = run(capsys, "bogus-verb")
    assert code == 2 and err.startswith("neuralmls: error: argument COMMAND: invalid choice")
    code, _, err = run(capsys, "train", w / "teapot.obj")  # a required option missing
    assert code == 2 and err.startswith("neuralmls: error: train: the following arguments are "
                                        "required: --control-points/-c, --output/-o")
    assert "(see 'neuralmls train --help')" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------- source asset (issue 26)
def _other_teapot(w):
    lines = (w / "teapot.obj").read_text().splitlines(keepends=True)
    (w / "other.obj").write_text("".join(ln.replace("0.171707", "0.171") for ln in lines))
    return w / "other.obj"


def test_require_source_asset_refuses_another_asset(capsys, rig_and_inputs):
    w = rig_and_inputs
    other = _other_teapot(w)
    _expect_error(capsys, w, 3, f"{other}: not the rig's source asset (same point count but "
                  "different positions); refused by --require-source-asset",
                  *_deform(w, "--require-source-asset", asset=other), output=w / "o.obj")
    code, _, err = run(capsys, *_deform(w, "--require-source-asset"))  # its own asset: fine
    assert code == 0 and "warning" not in err and (w / "o.obj").exists()


def test_deformation_for_another_rig_says_which_may_be_wrong(capsys, rig_and_inputs):
    w = rig_and_inputs
    cp = json.loads((w / "cp.json").read_text())
    cp["control_points"] = cp["control_points"][:5]
    cp["deformations"] = [{"name": "a", "offsets": {"spout_tip": [0, 0.1, 0]}}]
    write_json(w / "five.json", cp)
    _expect_error(capsys, w, 4, "defines 5 control points but the rig has 8 (the deformation, "
                  "the rig or the asset may be the wrong one)",
                  *_deform(w, deformation=str(w / "five.json")))
    write_json(w / "list.json", {"name": "l", "targets": [[0, 0, 0]] * 3})
    _expect_error(capsys, w, 4, "may be the wrong one", *_deform(w, deformation=str(w / "list.json")))


# --------------------------------------------------- one module per verb (issue 22)
def test_every_verb_is_a_module_of_the_one_shape():
    """Each verb of neuralmls.commands.VERBS is a module with NAME, add_parser and run, and
    the parser it adds runs that module's run; `python -m neuralmls` is the same CLI."""
    import argparse

    from neuralmls.commands import VERBS, build_parser, verb_module
    sub = argparse.ArgumentParser().add_subparsers(dest="command")
    for name in VERBS:
        module = verb_module(name)
        assert module.NAME == name
        assert module.add_parser(sub).get_default("func") is module.run
    choices = next(a for a in build_parser()._actions
                   if isinstance(a, argparse._SubParsersAction)).choices
    assert tuple(choices) == VERBS
    proc = subprocess.run([sys.executable, "-m", "neuralmls", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and all(v in proc.stdout for v in VERBS)


def test_scene_flags_are_the_formats_declarations(capsys):
    """--prim/--purpose/--instancing/--flatten are built from declared_options(verb): a verb
    has exactly the flags its declarations name, with their choices."""
    from neuralmls.runtime.formats import declared_options
    for verb in ("train", "deform", "preview"):
        assert main([verb, "--help"]) == 0
        text = capsys.readouterr().out
        keys = {o.key for o in declared_options(verb)}
        for option in declared_options():
            assert (f"--{option.key}" in text) == (option.key in keys), (verb, option.key)
    assert {o.key for o in declared_options("train")} == {"prim", "purpose"}
    assert [o.key for o in declared_options("deform")] == ["prim", "purpose", "instancing",
                                                           "flatten"]


def test_check_options_names_the_keys_and_who_takes_them():
    from neuralmls.runtime.errors import UsageError
    from neuralmls.runtime.formats import (AssetOptions, check_options, format_for,
                                           formats_taking)
    assert formats_taking("prim") == ["usd", "gltf"] and formats_taking("flatten") == ["usd"]
    with pytest.raises(UsageError, match=r"^prim, flatten cannot be used with obj files "
                                         r"\(only usd, gltf\)$"):
        check_options(format_for("a.obj"), AssetOptions(prims=("/a",), flatten=True))
    with pytest.raises(UsageError, match=r"^flatten cannot be used with gltf files \(only usd\)$"):
        check_options(format_for("a.glb"), AssetOptions(flatten=True))
    with pytest.raises(UsageError, match="unknown purpose"):
        check_options(format_for("a.usda"), AssetOptions(purposes=("nope",)))
    check_options(format_for("a.usda"), AssetOptions(prims=("/a",), instancing="deinstance"))
    check_options(format_for("a.obj"), AssetOptions())


def test_cli_names_the_refused_flags(capsys, work):
    """The CLI words check_options' refusal with its own flags, before the rig is read."""
    code, _, err = run(capsys, "deform", work / "missing.rig", work / "teapot.obj", "-d",
                       f"{work / 'cp.json'}:tall_lid", "-o", work / "o.obj", "--prim", "/a",
                       "--flatten")
    assert code == 2 and err.strip().endswith("--prim, --flatten cannot be used with obj files "
                                              "(only usd, gltf)")
    assert len(err.strip().splitlines()) == 1 and not (work / "o.obj").exists()
