"""The fuzz harnesses (fuzz/, `make fuzz`) as CI runs them: each one really fuzzes for a few
seconds (atheris/libFuzzer, coverage-guided, from seeds built out of ../shared/data and
the hostile-input tests) and fails on a finding: an uncaught exception (the CLI's exit 70),
an error message of more than one line, a hang over 10 s, peak RSS over 1 GB, or, for the
differential harnesses, the compiled and numpy readers disagreeing on the same bytes."""

import os
import subprocess
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "fuzz"))
import targets  # noqa: E402

SECONDS = 4
NAMES = list(targets.TARGETS)


@pytest.fixture(scope="session")
def fuzz_work(tmp_path_factory):
    """A fuzz work folder with the quick seed corpus and the fixture rig."""
    pytest.importorskip("atheris", reason="atheris (the 'fuzz' extra) is not installed")
    pytest.importorskip("torch", reason="the fixture rig is trained (torch, the 'train' extra)")
    work = tmp_path_factory.mktemp("fuzz")
    env = dict(os.environ, NEURALMLS_FUZZ_WORK=str(work))
    proc = subprocess.run([sys.executable, str(ROOT / "fuzz" / "corpus.py"), "--quick"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return work


@pytest.mark.parametrize("name", NAMES)
def test_harness_runs_without_a_finding(fuzz_work, name):
    if targets.TARGETS[name].differential and targets.compiled_available() is not None:
        pytest.skip(f"compiled readers unavailable: {targets.compiled_available()}")
    env = dict(os.environ, NEURALMLS_FUZZ_WORK=str(fuzz_work))
    proc = subprocess.run([sys.executable, str(ROOT / "fuzz" / "harness.py"), name,
                           f"-max_total_time={SECONDS}"], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    from run_all import parse_log
    stats = parse_log(log)
    assert stats["finding"] is None, log[-4000:]
    assert stats["execs"] > 0 and stats["cov"] > 0, log[-4000:]


def _register(monkeypatch, fn, accepts):
    monkeypatch.setitem(targets.TARGETS, "probe", targets.Target(fn, accepts, ""))


def test_documented_one_line_errors_pass(monkeypatch):
    from neuralmls.runtime.errors import AssetError

    def fn(data, ws):
        raise AssetError("a.obj: malformed vertex")
    _register(monkeypatch, fn, (AssetError,))
    assert targets.check("probe", b"", None) is None


@pytest.mark.parametrize("error", [KeyError("x"), RuntimeError("y"), ValueError("z")])
def test_undocumented_errors_are_findings(monkeypatch, error):
    from neuralmls.runtime.errors import AssetError

    def fn(data, ws):
        raise error
    _register(monkeypatch, fn, (AssetError,))
    with pytest.raises(type(error)):
        targets.check("probe", b"", None)


def test_a_documented_error_of_another_reader_is_a_finding(monkeypatch):
    from neuralmls.runtime.errors import AssetError, RigError

    def fn(data, ws):
        raise RigError("r.rig: no")
    _register(monkeypatch, fn, (AssetError,))
    with pytest.raises(RigError):
        targets.check("probe", b"", None)


@pytest.mark.parametrize("text", ["two\nlines", "", "a\rb"])
def test_multi_line_or_empty_messages_are_findings(monkeypatch, text):
    from neuralmls.runtime.errors import AssetError

    def fn(data, ws):
        raise AssetError(text)
    _register(monkeypatch, fn, (AssetError,))
    with pytest.raises(targets.Crash):
        targets.check("probe", b"", None)


def test_log_parser_reads_libfuzzer_stats():
    from run_all import parse_log
    log = ("#2 INITED cov: 10 ft: 12 corp: 3/1Kb exec/s: 0 rss: 1Mb\n"
           "#3220 DONE   cov: 1085 ft: 1330 corp: 60/687Kb lim: 49150 exec/s: 153 rss: 319Mb\n"
           "stat::number_of_executed_units: 3220\n")
    assert parse_log(log) == {"execs": 3220, "cov": 1085, "ft": 1330, "corpus": 60,
                              "finding": None}
    crash = log + "=== Uncaught Python exception: ===\nKeyError: 'x'\n"
    assert parse_log(crash)["finding"] == "KeyError: 'x'"
    assert parse_log(log + "==1== ERROR: libFuzzer: timeout after 11 seconds\n")["finding"]


def test_array_comparisons_in_instrumented_code_do_not_leak():
    """atheris's native comparison tracer keeps every non-bool result alive: each
    ``buf == 10`` on an array in an instrumented reader leaked the array (~45 kB per OBJ
    input, 1 GB within two minutes). The harness's wrapper compares arrays itself: results
    are the same for every operator, with a constant on either side, and memory stays flat."""
    atheris = pytest.importorskip("atheris", reason="atheris (the 'fuzz' extra) is not installed")
    import tracemalloc

    import numpy as np

    import harness
    native = atheris._trace_cmp
    try:
        harness.array_safe_compare(atheris)
        if atheris._trace_cmp is native:
            pytest.skip("this Python encodes comparison ops differently (3.12+)")

        @atheris.instrument_func
        def compare(b, c):
            return [b < c, b <= c, b == c, b != c, b > c, b >= c,
                    b < 7, 7 <= b, b == 7, 7 != b, b > 7, 7 >= b, len(b) > 3]
        b, c = np.arange(20) % 11, np.full(20, 5)
        want = [b < c, b <= c, b == c, b != c, b > c, b >= c,
                b < 7, 7 <= b, b == 7, 7 != b, b > 7, 7 >= b, True]
        for got, expected in zip(compare(b, c), want, strict=True):
            assert np.array_equal(got, expected)
        big = np.arange(200_000) % 13
        compare(big, big)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(30):
            compare(big, big)
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        assert grown < 1_000_000, f"{grown / 1e6:.1f} MB kept by 30 calls"  # leaking: ~70 MB
    finally:
        atheris._trace_cmp = native
