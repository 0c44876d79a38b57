"""Line coverage a harness's corpus reaches: its seeds and every input the fuzzer kept
(fuzz/work/corpus/NAME + fuzz/work/runs/NAME) replayed once under coverage.py, reported
per project file it executed (the readers' own files first), plus the total.

    python fuzz/coverage_report.py [NAME ...]      # default: every harness with a corpus

Writes fuzz/work/coverage.json. numba-compiled code runs compiled, so the kernels' lines
show as not covered (the differential harnesses compare them with the numpy path).
"""

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))


def replay_under_coverage(name, work):
    import coverage
    cov = coverage.Coverage(data_file=None, include=[str(ROOT / "runtime" / "*"),
                                                     str(ROOT / "neuralmls" / "*")])
    files = [p for folder in ("corpus", "runs") for p in sorted((work / folder / name).glob("*"))
             if p.is_file()]
    cov.start()
    try:
        import targets
        ws = targets.Workspace()
        for p in files:
            try:
                targets.check(name, p.read_bytes(), ws)
            except Exception:  # noqa: BLE001 - findings are the fuzzer's business here
                pass
        ws.close()
    finally:
        cov.stop()
    per_file = {}
    for path in cov.get_data().measured_files():
        _, statements, _, missing, _ = cov.analysis2(path)
        if statements:
            rel = str(Path(path).relative_to(ROOT))
            per_file[rel] = (len(statements) - len(missing), len(statements))
    hit = sum(h for h, _ in per_file.values())
    total = sum(n for _, n in per_file.values())
    own = {f: v for f, v in per_file.items()
           if any(frag in f for frag in targets.TARGETS[name].reads)}
    return {"inputs": len(files), "lines": hit, "statements": total, "files": per_file,
            "reader_lines": sum(h for h, _ in own.values()),
            "reader_statements": sum(n for _, n in own.values()), "reader_files": own}


def _pct(hit, total):
    return f"{hit}/{total} lines {100 * hit / max(1, total):.0f}%"


def main():
    import subprocess
    import targets
    work = targets.WORK
    names = sys.argv[1:] or [n for n in targets.TARGETS if (work / "runs" / n).is_dir()]
    results = {}
    for name in names:  # one process per harness: each starts with nothing imported
        out = subprocess.run([sys.executable, __file__, "--one", name], capture_output=True,
                             text=True, cwd=ROOT)
        if out.returncode != 0:
            print(f"coverage: {name}: failed: {out.stderr.strip()[-300:]}")
            continue
        r = results[name] = json.loads(out.stdout)
        own = ", ".join(f"{Path(f).name} {h}/{n}" for f, (h, n) in sorted(r["reader_files"].items()))
        print(f"coverage: {name:15s} {r['inputs']:5d} inputs; reader files "
              f"{_pct(r['reader_lines'], r['reader_statements'])} ({own}); all "
              f"{len(r['files'])} project files it ran {_pct(r['lines'], r['statements'])}",
              flush=True)
    (work / "coverage.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        import targets
        print(json.dumps(replay_under_coverage(sys.argv[2], targets.WORK)))
    else:
        main()
