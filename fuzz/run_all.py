"""`make fuzz`: every harness (or those named) for FUZZ_SECONDS each, at most FUZZ_JOBS at a
time, then one line per harness: seconds run, executions, coverage (libFuzzer's ``cov``:
instrumented edges reached; ``ft``: features), corpus size and findings.

    python fuzz/run_all.py [--seconds 600] [--jobs 2] [--segment SECONDS] [--no-corpus]
                           [--no-coverage] [NAME ...]

Each harness runs as one process for its whole time, or in segments of ``--segment``
seconds that share its corpus (see :func:`run`; coverage carries over).

Exit status 1 when any harness found something (its input is in fuzz/work/findings/NAME/,
its log in fuzz/work/logs/NAME.log; replay it with
``python fuzz/harness.py NAME --replay FILE``).
"""

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

STATS = re.compile(r"^#(\d+)\s+(?:DONE|pulse|NEW|REDUCE|INITED|RELOAD)\s+cov: (\d+) ft: (\d+)"
                   r"(?: corp: (\d+))?", re.M)


def parse_log(text):
    """{'execs', 'cov', 'ft', 'corpus', 'finding'} from a libFuzzer log."""
    execs = re.findall(r"stat::number_of_executed_units: (\d+)", text)
    stats = STATS.findall(text)
    last = stats[-1] if stats else ("0", "0", "0", "0")
    finding = None
    for pattern in (r"ERROR: libFuzzer: (.+)", r"=== Uncaught Python exception: ===\n(.+)",
                    r"==\d+== ERROR: libFuzzer: (.+)"):
        m = re.search(pattern, text)
        if m:
            finding = m.group(1).strip()
            break
    return {"execs": int(execs[-1]) if execs else int(last[0]), "cov": int(last[1]),
            "ft": int(last[2]), "corpus": int(last[3] or 0), "finding": finding}


def start(name, seconds, python, work):
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log = open(logs / f"{name}.log", "w")
    cmd = [python, str(HERE / "harness.py"), name, f"-max_total_time={seconds}"]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=HERE.parent)
    return proc, log, time.monotonic()


def run(names, seconds, jobs, python=sys.executable, work=None, segment=None):
    """Fuzz each harness for ``seconds`` in processes of at most ``segment`` seconds each
    (None: one process). The segments share the harness's corpus (fuzz/work/runs/NAME), so
    coverage carries over, while each process's RSS is its own: under atheris's
    instrumentation a process grows by kilobytes per input, which over ten minutes of a
    fast harness passes the 1 GB limit without any input needing it. A finding ends the
    harness's run."""
    import targets
    work = Path(work or targets.WORK)
    segment = min(segment or seconds, seconds)
    pending, running, results = list(names), [], {}
    done = {}  # name -> {"seconds", "execs", "segments"} of its finished segments
    while pending or running:
        while pending and len(running) < jobs:
            name = pending.pop(0)
            left = seconds - done.get(name, {}).get("seconds", 0)
            running.append((name, *start(name, min(segment, left), python, work)))
        time.sleep(1)
        for item in list(running):
            name, proc, log, t0 = item
            if proc.poll() is None:
                if time.monotonic() - t0 > segment + 300:  # libFuzzer did not stop itself
                    proc.kill()
                continue
            log.close()
            running.remove(item)
            for ws in (work / "tmp").glob(f"ws-{proc.pid}-*"):  # its own workspace only
                shutil.rmtree(ws, ignore_errors=True)
            text = (work / "logs" / f"{name}.log").read_text(errors="replace")
            shutil.copy(work / "logs" / f"{name}.log",
                        work / "logs" / f"{name}.{done.get(name, {}).get('segments', 0)}.log")
            res = parse_log(text)
            so_far = done.setdefault(name, {"seconds": 0, "execs": 0, "segments": 0})
            so_far["seconds"] += round(time.monotonic() - t0)
            so_far["execs"] += res["execs"]
            so_far["segments"] += 1
            res.update(name=name, rc=proc.returncode, seconds=so_far["seconds"],
                       execs=so_far["execs"], segments=so_far["segments"])
            if proc.returncode != 0 and res["finding"] is None:
                res["finding"] = f"exit {proc.returncode} (see fuzz/work/logs/{name}.log)"
            if res["finding"] is None and so_far["seconds"] < seconds - 5:
                pending.insert(0, name)  # its next segment
                continue
            results[name] = res
            print(line(res), flush=True)
    old = json.loads((work / "results.json").read_text()) if (work / "results.json").is_file() else {}
    (work / "results.json").write_text(json.dumps({**old, **results}, indent=1))
    return results


def line(r):
    return (f"fuzz: {r['name']:15s} {r['seconds']:5d} s  {r['execs']:9d} execs  cov {r['cov']:5d}  "
            f"ft {r['ft']:6d}  corpus {r['corpus']:5d}  segments {r.get('segments', 1):3d}  "
            f"{'FINDING: ' + r['finding'] if r['finding'] else 'no finding'}")


def main():
    import targets
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help=f"harnesses (default: all: {', '.join(targets.TARGETS)})")
    ap.add_argument("--seconds", type=int, default=int(os.environ.get("FUZZ_SECONDS", 600)))
    ap.add_argument("--jobs", type=int, default=int(os.environ.get("FUZZ_JOBS", 2)))
    ap.add_argument("--segment", type=int, default=int(os.environ.get("FUZZ_SEGMENT", 0)) or None,
                    help="seconds a fuzzing process runs before the next one takes over the "
                         "corpus (0: one process for the whole run)")
    ap.add_argument("--no-corpus", action="store_true", help="keep the seeds already built")
    ap.add_argument("--no-coverage", action="store_true", help="skip the line-coverage replay")
    args = ap.parse_args()
    unknown = [n for n in args.names if n not in targets.TARGETS]
    if unknown:
        sys.exit(f"unknown harness(es) {', '.join(unknown)} (one of {', '.join(targets.TARGETS)})")
    if not args.no_corpus:
        subprocess.run([sys.executable, str(HERE / "corpus.py")], check=True)
    results = run(args.names or list(targets.TARGETS), args.seconds, args.jobs,
                  segment=args.segment or None)
    print("fuzz: summary")
    for r in results.values():
        print(line(r))
    # line coverage of each harness's corpus (seeds + what the fuzzer kept), replayed once
    if not args.no_coverage:
        subprocess.run([sys.executable, str(HERE / "coverage_report.py"), *results])
    sys.exit(1 if any(r["finding"] for r in results.values()) else 0)


if __name__ == "__main__":
    main()
