"""Run one fuzz target (:mod:`targets`) under atheris (libFuzzer, coverage-guided).

    python fuzz/harness.py NAME [libFuzzer flags] [corpus folders]
    python fuzz/harness.py NAME --replay FILE...   # run inputs once (a crash reproduces)

Defaults added unless given: -timeout=10 (a hang over 10 s is a finding),
-rss_limit_mb=1024 (peak RSS over 1 GB is a finding), -max_len from the target,
-print_final_stats=1, and the corpus folders fuzz/work/runs/NAME (new inputs, kept
between runs) and fuzz/work/corpus/NAME (the seeds, see corpus.py); findings are written
to fuzz/work/findings/NAME/.

The project's modules are imported inside atheris's instrumentation (so libFuzzer sees
their branches) by running the target on an empty input and a few seeds before fuzzing
(:func:`warm_up`); numba code has no coverage (the differential targets compare it with
the numpy path instead).
"""

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # the machine's cores are shared; one input at a time


WARM_SEEDS = 40


def _own_peak_rss():
    """Make libFuzzer's -rss_limit_mb measure this process alone.

    libFuzzer reads the peak RSS from getrusage, and Linux carries that count over an exec
    from the memory of the process that started us: launched by a large parent (pytest
    after a few hundred tests, 1.2 GB), the harness would report an out-of-memory before
    its first input. A forked child starts its count anew, so when the inherited peak is
    far above this process's own high-water mark (VmHWM), run ourselves again in one and
    exit with its status."""
    import resource
    import signal
    inherited_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return
    own_kb = next((int(line.split()[1]) for line in status.splitlines()
                   if line.startswith("VmHWM:")), inherited_kb)
    if inherited_kb <= own_kb + (64 << 10):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: a fresh peak-RSS count from here on
        os.execv(sys.executable, [sys.executable, *sys.argv])
    signal.signal(signal.SIGTERM, lambda signum, _: os.kill(pid, signum))
    _, wait_status = os.waitpid(pid, 0)
    sys.exit(os.waitstatus_to_exitcode(wait_status))


def _defaults(name, argv, max_len):
    work = Path(os.environ.get("NEURALMLS_FUZZ_WORK", HERE / "work"))
    flags = [a for a in argv if a.startswith("-")]
    given = {a.split("=", 1)[0] for a in flags}
    out = list(argv)
    for flag, value in (("-timeout", "10"), ("-rss_limit_mb", "1024"),
                        ("-max_len", str(max_len)), ("-print_final_stats", "1")):
        if flag not in given:
            out.append(f"{flag}={value}")
    if "-artifact_prefix" not in given:
        findings = work / "findings" / name
        findings.mkdir(parents=True, exist_ok=True)
        out.append(f"-artifact_prefix={findings}/")
    if not [a for a in argv if not a.startswith("-")]:
        runs, seeds = work / "runs" / name, work / "corpus" / name
        runs.mkdir(parents=True, exist_ok=True)
        out += [str(runs)] + ([str(seeds)] if seeds.is_dir() else [])
    return out


def _not_instrumented():
    """targets.NOT_INSTRUMENTED, read without importing targets (which imports the
    project, before the instrumentation would see it)."""
    import ast
    tree = ast.parse((HERE / "targets.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "NOT_INSTRUMENTED":
            return list(ast.literal_eval(node.value))
    return []


def array_safe_compare(atheris):
    """Keep atheris's comparison tracing from leaking numpy arrays.

    atheris rewrites every comparison in instrumented code into a call of
    ``atheris._trace_cmp(a, b, op, counter, is_const)``, looked up on the module at each
    call. Its native version keeps a reference to a result that is not a bool: every
    ``buf == 10`` on an array leaked the whole boolean array, ~45 kB per OBJ input, until
    libFuzzer's 1 GB limit stopped the run within two minutes (measured with tracemalloc
    inside the fuzzed callback). Comparisons with an array operand are therefore done here
    in Python (an array comparison gives libFuzzer nothing to learn from anyway); all the
    others still go to the native tracer. Called before instrumenting (the warm-up) and
    at every input, because ``atheris.Fuzz`` puts its native tracer back on the module
    when it starts (a no-op once the wrapper is there). Only where the op argument is the
    plain index into ``dis.cmp_op`` (Python 3.11; 3.12+ encode it differently)."""
    import operator

    import numpy as np
    from atheris.version_dependent import CMP_OP_SHIFT_AMOUNT
    native = atheris._trace_cmp
    if CMP_OP_SHIFT_AMOUNT != 0 or getattr(native, "array_safe", False):
        return
    ops = (operator.lt, operator.le, operator.eq, operator.ne, operator.gt, operator.ge)

    def trace_cmp(a, b, op, counter, is_const):
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return ops[op](a, b)
        return native(a, b, op, counter, is_const)
    trace_cmp.array_safe = True
    atheris._trace_cmp = trace_cmp


def warm_up(name, ws, targets, seeds=WARM_SEEDS):
    """Run the target once on an empty input and on a few seeds before fuzzing: every
    module it imports lazily (torch for a batch train job's settings, numba's kernels...)
    is imported now, inside the instrumentation and before libFuzzer's per-input timeout
    runs. What these runs find, the fuzzing finds again (the seeds are its corpus)."""
    work = Path(os.environ.get("NEURALMLS_FUZZ_WORK", HERE / "work"))
    files = sorted((work / "corpus" / name).glob("*"))[:seeds]
    for data in [b""] + [f.read_bytes() for f in files]:
        try:
            targets.check(name, data, ws)
        except Exception:  # noqa: BLE001, S110 - reported when libFuzzer runs it
            pass


def replay(name, files):
    """Run each file through the target once; exit 1 on the first finding."""
    import targets
    ws = targets.Workspace()
    try:
        for f in files:
            data = Path(f).read_bytes()
            targets.check(name, data, ws)
            print(f"{f}: ok")
    finally:
        ws.close()


def main(argv):
    if len(argv) < 2 or argv[1].startswith("-"):
        sys.exit(__doc__)
    _own_peak_rss()
    name, rest = argv[1], argv[2:]
    if rest[:1] == ["--replay"]:
        return replay(name, rest[1:])
    import atheris
    array_safe_compare(atheris)
    with atheris.instrument_imports(include=["neuralmls"], exclude=_not_instrumented()):
        import targets
        if name not in targets.TARGETS:
            sys.exit(f"unknown target {name!r} (one of {', '.join(targets.TARGETS)})")
        target = targets.TARGETS[name]
        if target.differential:
            why = targets.compiled_available()
            if why is not None:
                sys.exit(f"{name}: the compiled path is not available ({why})")
        ws = targets.Workspace()
        warm_up(name, ws, targets)

    def one_input(data):
        array_safe_compare(atheris)  # (a no-op once the wrapper is in place)
        targets.check(name, data, ws)

    atheris.Setup([argv[0], *_defaults(name, rest, target.max_len)], one_input)
    try:
        atheris.Fuzz()
    finally:
        ws.close()


if __name__ == "__main__":
    main(sys.argv)
