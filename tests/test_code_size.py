"""The layout's measures (issue 22), kept: no non-test module over 500 lines and no
function over 80, except the unrolled compiled MLS kernel (one straight-line solve, written
out so numba keeps it in registers)."""

import ast

from conftest import ROOT

PACKAGES = ("runtime", "exporters", "training", "neuralmls", "blender_addon", "fuzz", "tools")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
EXEMPT = {("runtime/mls_kernel.py", "_kernel")}


def _modules():
    for package in PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py"))


def test_the_measures_see_the_modules():
    names = {p.relative_to(ROOT).as_posix() for p in _modules()}
    assert {"runtime/deform.py", "neuralmls/commands/deform.py",
            "runtime/formats/usd/format.py"} <= names


def test_no_module_over_500_lines():
    long = {p.relative_to(ROOT).as_posix(): n for p in _modules()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, long


def test_no_function_over_80_lines():
    long = {}
    for path in _modules():
        where = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES and (where, node.name) not in EXEMPT:
                    long[f"{where}:{node.name}"] = lines
    assert not long, long
