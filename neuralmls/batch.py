"""Batch jobs run on Dask: a manifest (:mod:`neuralmls.manifest`) of train/deform jobs,
resumable and failure-isolated.

Execution: deform jobs sharing a (rig, asset) pair run as one task, so a worker loads the
rig once and evaluates that asset's weights once for all its deformations and
temperatures. Tasks run on a Dask cluster: an embedded ``LocalCluster`` of worker
processes by default, or an existing scheduler (``tcp://host:8786``). A task whose worker
dies is retried on another worker (bounded); its jobs always end in the report, as
succeeded or failed. A report line (JSON) is appended per job as it finishes, and one
summary line (``{"summary": ...}``, naming every failed job) when the run ends. A cluster
that has had no worker for ``worker_wait`` seconds (an existing scheduler nobody attached
workers to, or workers that all died) fails the jobs still to run with a message saying
so, instead of waiting forever. Exit code: 0 all succeeded, 1 some failed, 2 invalid
manifest.

Idempotence under Dask's recomputation. Dask may run a task again after it finished: a
worker holding its result dies while a client still wants it, or a task is retried. The
tasks here write files, so a second run must not redo or rewrite anything. The worker
writes a small *completion record* for each job that succeeded (atomically, under
``<output root>/.neuralmls-batch/``, before the task returns): job id, input files and
their sha256, output and its sha256. Before running a job, a task (first run or
recomputation alike) and a rerun's client look for the job's record, or its last
successful report line: a job whose output exists and whose inputs and output still match
is not run again. So a recomputed train never rewrites a rig the deforms already read (rig
bytes are not reproducible: the training record holds timings), no job's outcome lives
only in a worker's memory, and the client releases each task's result as soon as it has
read it. Records and report lines are untrusted: anything malformed reads as "not done".
"""

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from neuralmls.runtime.atomic_io import atomic_write_text, remove_stale_temporaries, shown
from neuralmls.runtime.bounded_read import read_regular_file
from neuralmls.runtime.errors import NeuralMLSError, OutputError, UsageError

from .manifest import check_report_path, load_jobs, train_config

RETRIES = 2
MAX_WORKERS = 1024  # local worker processes
WORKER_WAIT = 120.0  # seconds a cluster may have no worker before the jobs left fail
POLL = 1.0  # seconds between checks on the cluster's workers while nothing finishes
RECORD_FOLDER = ".neuralmls-batch"  # completion records, in the output root
RECORD_FORMAT = "neuralmls-batch-record"
RECORD_VERSION = 1
RECORD_LIMIT = 1 << 20  # bytes of a completion record read back (a few hundred in practice)
ERROR_CHARS = 300  # characters of a failed job's error in the run's summary
FAILURES_SHOWN = 20  # failed jobs named on the console (all of them in --json and the report)


# --------------------------------------------------------------------------- running
def file_hash(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def input_hashes(job, hashes=None):
    """{input path: sha256, or None when it is not a readable file}; ``hashes`` memoises
    by path and stat while one run checks many jobs sharing inputs."""
    out = {}
    for p in job.inputs():
        try:
            out[p] = _cached_hash(p, hashes) if Path(p).is_file() else None
        except OSError:  # vanished or unreadable: not up to date (the job says why)
            out[p] = None
    return out


def _cached_hash(path, hashes):
    if hashes is None:
        return file_hash(path)
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in hashes:
        hashes[key] = file_hash(path)
    return hashes[key]


# --------------------------------------------------------------------------- completion records
def record_path(output, folder):
    """The completion record of the job writing ``output`` (one record per output)."""
    name = hashlib.sha256(os.fsencode(str(output))).hexdigest()[:32]
    return os.path.join(str(folder), f"{name}.json")


def read_record(path):
    """The completion record at ``path`` as a dict, or None: missing, not a regular file,
    too large, malformed or of another format all read as "no record" (untrusted)."""
    if not path:
        return None
    try:
        raw = read_regular_file(path, RECORD_LIMIT, OutputError, "completion record")
        rec = json.loads(raw.decode("utf-8"))
    except (NeuralMLSError, OSError, ValueError, RecursionError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != RECORD_FORMAT or \
            rec.get("version") != RECORD_VERSION:
        return None
    return rec


def _write_record(path, res):
    """Write the completion record of the succeeded job ``res`` (atomic)."""
    rec = {"format": RECORD_FORMAT, "version": RECORD_VERSION, "job": res["job"],
           "kind": res["kind"], "output": res["output"], "output_sha256": res["output_sha256"],
           "inputs": res["inputs"], "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    atomic_write_text(path, json.dumps(rec, sort_keys=True) + "\n")


def matches(record, job_id, output, inputs, hashes=None):
    """Whether ``record`` (a completion record or a report line, untrusted) shows the job
    ``job_id`` done with exactly these ``inputs`` ({path: sha256}) and the ``output`` as it
    is now; any field missing or of the wrong kind means no."""
    if not isinstance(record, dict) or record.get("status", "succeeded") != "succeeded":
        return False
    if record.get("job") != job_id or record.get("output", output) != output:
        return False
    recorded = record.get("inputs")
    if not isinstance(recorded, dict) or not inputs or \
            any(h is None or recorded.get(p) != h for p, h in inputs.items()):
        return False
    expected = record.get("output_sha256")
    if not isinstance(expected, str) or not Path(output).is_file():
        return False
    try:
        return _cached_hash(output, hashes) == expected
    except OSError:
        return False


def run_task(jobs_payload):
    """Run one task (a train job, or deform jobs sharing a rig and asset) on a worker.

    Returns a list of per-job result dicts; a failing job does not stop the others. A job
    whose completion record matches its inputs and output is not run again (``reused``):
    Dask may run a finished task a second time, and a rig in use must not be rewritten.
    """
    from neuralmls.runtime.cpu import tune_allocator
    tune_allocator()  # workers are processes of ours: same allocator settings as the CLI
    results = []
    rig = None
    for payload in jobs_payload:
        start = time.perf_counter()
        res = {"job": payload["id"], "kind": payload["kind"], "output": payload["output"],
               "index": payload["index"]}
        record = payload.get("record")
        try:
            res["inputs"] = {p: file_hash(p) for p in payload["inputs"] if Path(p).is_file()}
            if record and matches(read_record(record), payload["id"], payload["output"],
                                  {p: res["inputs"].get(p) for p in payload["inputs"]}):
                res.update(status="succeeded", reused=True)
            else:
                if payload["kind"] == "train":
                    _run_train(payload["spec"])
                else:
                    rig = _run_deform(payload["spec"], rig)
                res["status"] = "succeeded"
            res["output_sha256"] = file_hash(payload["output"])
            if record and not res.get("reused"):
                _write_record(record, res)
        except NeuralMLSError as exc:
            res.update(status="failed", error=str(exc), exit_code=exc.exit_code)
        except Exception as exc:  # a bug or an unexpected library error: isolate the job
            res.update(status="failed", error=f"internal error: {type(exc).__name__}: {exc}")
        res["seconds"] = round(time.perf_counter() - start, 3)
        res["worker_pid"] = os.getpid()
        results.append(res)
    return results


def _run_train(spec):
    from .service import train_rig
    train_rig(spec["asset"], spec["control_points"], spec["output"], train_config(spec),
              temperature=spec.get("temperature"), mode=spec.get("mode", "rigid"),
              prims=spec.get("prim"), purposes=spec.get("purpose"))


def _run_deform(spec, rig):
    """One deform job (any format) through the service; returns the rig, loaded once per
    task."""
    from . import service
    if rig is None or rig.path != spec["rig"] or spec.get("rig_sha256") not in (None, rig.sha256):
        rig = service.load_rig(spec["rig"], expect_sha256=spec.get("rig_sha256"))
    options = service.asset_options(spec.get("prim"), spec.get("purpose"),
                                    spec.get("instancing", "transform"), spec.get("flatten"))
    service.deform(rig, spec["asset"], spec["deformation"], spec["output"],
                   temperature=spec.get("temperature"), mode=spec.get("mode"),
                   animate=bool(spec.get("animate")), options=options,
                   require_source_asset=bool(spec.get("require_source_asset")))
    return rig


def group_tasks(jobs):
    """Tasks: each train job alone; deform jobs grouped by (rig, asset)."""
    tasks, groups = [], {}
    for j in jobs:
        if j.kind == "train":
            tasks.append([j])
        else:
            key = (j.spec["rig"], j.spec["asset"])
            if key not in groups:
                groups[key] = []
                tasks.append(groups[key])
            groups[key].append(j)
    return tasks


REPORT_LIMIT = 1 << 30  # bytes of an existing report read back (~1M job lines)


def read_report(path):
    """Last line per job id of an existing JSON-lines report (untrusted: lines that are not
    a JSON object with a string ``job`` are ignored; a report that is not a regular file
    of at most REPORT_LIMIT bytes is refused with OutputError)."""
    last = {}
    if not path or not os.path.lexists(path):
        return last
    raw = read_regular_file(path, REPORT_LIMIT, OutputError, "batch report")
    for line in raw.decode("utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except (ValueError, RecursionError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("job"), str):
            last[rec["job"]] = rec
    return last


def is_up_to_date(job, record, completion=None, hashes=None):
    """Whether ``record`` (the job's last report line) or ``completion`` (the path of its
    completion record) shows ``job`` done with its current inputs and output (untrusted:
    any field of the wrong kind means no). ``hashes`` memoises file hashes."""
    if not Path(job.output).is_file():
        return False
    candidates = [rec for rec in (record, read_record(completion) if completion else None)
                  if isinstance(rec, dict) and rec.get("status", "succeeded") == "succeeded"]
    if not candidates:
        return False
    inputs = input_hashes(job, hashes)
    return any(matches(rec, job.id, job.output, inputs, hashes) for rec in candidates)


def one_line(text, limit=ERROR_CHARS):
    """The first non-empty line of ``text``, at most ``limit`` characters."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    first = lines[0] if lines else "(no message)"
    return first if len(first) <= limit else first[:limit - 3] + "..."


@dataclass
class BatchSummary:
    succeeded: int = 0
    failed: int = 0
    skipped: int = 0
    seconds: float = 0.0
    report: str = None
    failures: list = field(default_factory=list)  # {job, index, kind, output, error}, by index

    @property
    def exit_code(self):
        return 1 if self.failed else 0

    def as_dict(self):
        return {"succeeded": self.succeeded, "failed": self.failed, "skipped": self.skipped,
                "seconds": round(self.seconds, 3), "report": self.report,
                "failures": self.failures}

    def text(self, limit=FAILURES_SHOWN):
        """The run's summary for a console: one line of counts, then one line per failed
        job (at most ``limit``; all of them are in the report)."""
        lines = [f"{self.succeeded} succeeded, {self.failed} failed, {self.skipped} skipped "
                 f"(up to date) in {self.seconds:.1f} s; report: {self.report}"]
        for f in self.failures[:limit]:
            lines.append(f"failed: {f['job']} (job {f['index']}) -> {shown(f['output'])}: "
                         f"{f['error']}")
        if len(self.failures) > limit:
            lines.append(f"... and {len(self.failures) - limit} more failed jobs (all named "
                         "in the report)")
        return "\n".join(lines)


def _client(scheduler, workers):
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError) as exc:
            raise UsageError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=50)
    return Client(cluster), cluster


def run_batch(manifest, report=None, workers=None, scheduler=None, output_root=None,
              allow_outside=False, client=None, progress=False, on_result=None,
              worker_wait=WORKER_WAIT):
    """Validate, then run a manifest. Returns BatchSummary (raises ManifestError when invalid).

    worker_wait : seconds the cluster may have no worker before the jobs left fail
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or not 1 <= workers <= MAX_WORKERS):
        raise UsageError(f"workers must be a whole number between 1 and {MAX_WORKERS}, "
                         f"got {workers!r}")
    if isinstance(worker_wait, bool) or not isinstance(worker_wait, (int, float)) or \
            not 0 < worker_wait <= 86400:
        raise UsageError(f"the wait for workers must be a number of seconds in (0, 86400], "
                         f"got {worker_wait!r}")
    jobs = load_jobs(manifest, output_root=output_root, allow_outside=allow_outside)
    report = Path(report) if report else Path(manifest).with_suffix(".report.jsonl")
    check_report_path(report, manifest, jobs)
    previous = read_report(report)
    start = time.perf_counter()
    summary = BatchSummary(report=str(report))
    out_root = Path(output_root).resolve() if output_root else Path(manifest).resolve().parent
    records = out_root / RECORD_FOLDER
    hashes = {}
    todo = [j for j in jobs if not is_up_to_date(j, previous.get(j.id),
                                                 record_path(j.output, records), hashes)]
    del hashes
    done_ids = {j.id for j in jobs} - {j.id for j in todo}
    summary.skipped = len(done_ids)
    folders = [(f, "this output folder") for f in sorted({str(Path(j.output).parent) for j in todo})]
    for folder, what in folders + ([(str(records), "this folder for the jobs' completion "
                                     "records")] if todo else []):
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{shown(folder)}: cannot create {what} "
                              f"({exc.strerror or exc})") from None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), initial=summary.skipped, desc="batch", unit="job")
    append = _report_appender(report)

    def record(res):
        append(res)
        if res["status"] == "succeeded":
            if res.get("reused"):
                summary.skipped += 1
            else:
                summary.succeeded += 1
        else:
            summary.failed += 1
            summary.failures.append({"job": res["job"], "index": res["index"],
                                     "kind": res["kind"], "output": res["output"],
                                     "error": one_line(res.get("error", ""))})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=summary.failed)
        if on_result is not None:
            on_result(res)

    if todo:
        own = client is None
        cluster = None
        if own:
            client, cluster = _client(scheduler, workers or os.cpu_count() or 1)
        try:
            _execute(client, todo, done_ids, record, worker_wait, records)
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    if bar is not None:
        bar.close()
    _remove_stale_temporaries(jobs, records)
    summary.failures.sort(key=lambda f: f["index"])
    summary.seconds = time.perf_counter() - start
    append({"summary": {k: v for k, v in summary.as_dict().items() if k != "report"}})
    return summary


def _report_appender(report):
    """A function appending one JSON line to the report. The first line of a run starts
    on a line of its own, even after a report whose last line a killed run left cut."""
    state = {"first": True}

    def append(entry):
        line = json.dumps(entry, default=str) + "\n"
        try:
            if state["first"]:
                state["first"] = False
                with open(report, "rb") as fh:
                    fh.seek(0, os.SEEK_END)
                    if fh.tell():
                        fh.seek(-1, os.SEEK_END)
                        line = ("" if fh.read(1) == b"\n" else "\n") + line
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise OutputError(f"{shown(report)}: cannot read the report ({exc.strerror or exc})") \
                from None
        try:
            with open(report, "a", encoding="utf-8") as fh:
                fh.write(line)
        except OSError as exc:
            raise OutputError(f"{shown(report)}: cannot write the report ({exc.strerror or exc})") \
                from None

    return append


def _remove_stale_temporaries(jobs, records):
    """Temporary files of atomic writes (outputs and completion records) whose worker was
    killed before the rename (every job has ended: none of them is being written)."""
    folders = {}
    for j in jobs:
        folders.setdefault(str(Path(j.output).parent), set()).add(Path(j.output).name)
        folders.setdefault(str(records), set()).add(Path(record_path(j.output, records)).name)
    for folder, names in sorted(folders.items()):
        if os.path.isdir(folder):
            remove_stale_temporaries(folder, targets=names)


def _payload(job, records):
    return {"id": job.id, "kind": job.kind, "spec": job.spec, "output": job.output,
            "index": job.index, "inputs": job.inputs(),
            "record": record_path(job.output, records)}


class NoWorkers(Exception):
    """The cluster has had no worker for the allowed time (message: for the report)."""


def _failed(job, error):
    return {"job": job.id, "kind": job.kind, "output": job.output, "index": job.index,
            "status": "failed", "error": error, "seconds": 0}


def _task_error(exc):
    """A report's error for a task that did not return: its worker died, or the task could
    not run there (e.g. the worker cannot import neuralmls)."""
    if type(exc).__name__ == "KilledWorker":
        return f"worker lost after {RETRIES} retries (KilledWorker)"
    detail = (str(exc).strip().splitlines() or [""])[0][:200]
    return f"the task failed on its worker: {type(exc).__name__}" + (f": {detail}" if detail else "")


def _next_done(client, ac, running, worker_wait):
    """The next finished future of ``ac``; NoWorkers once the cluster has had no worker
    for ``worker_wait`` seconds while ``running`` futures wait."""
    from distributed import wait
    idle_since = None
    while not ac.has_ready():
        try:
            wait(running, timeout=POLL, return_when="FIRST_COMPLETED")
            break
        except TimeoutError:
            pass
        if client.scheduler_info().get("workers"):
            idle_since = None
            continue
        now = time.monotonic()
        idle_since = now if idle_since is None else idle_since
        if now - idle_since >= worker_wait:
            raise NoWorkers(f"no Dask worker for {worker_wait:g} s: the cluster has none "
                            "(start workers, e.g. `dask worker ADDRESS`, or run without "
                            "--scheduler)")
    return next(ac)


def _execute(client, todo, done_ids, record, worker_wait, records):
    """Submit tasks in dependency order; record every job exactly once. Each task's
    result is released as soon as it is read: the completion records and the report hold
    it, and a result the scheduler keeps is one it recomputes when its worker dies."""
    from distributed import as_completed
    tasks = group_tasks(todo)
    index_of = {j.id: j.index for j in todo}
    failed_ids = set()
    pending = set(range(len(tasks)))
    futures = {}  # key -> (task index, future)

    def ready(t):
        return all(d in done_ids or d in failed_ids for j in tasks[t] for d in j.needs)

    def submit_ready(ac):
        for t in sorted(pending):
            if ready(t):
                pending.discard(t)
                blocked = [d for j in tasks[t] for d in j.needs if d in failed_ids]
                if blocked:
                    for j in tasks[t]:
                        failed_ids.add(j.id)
                        bad = next(d for d in j.needs if d in failed_ids)
                        record(_failed(j, f"a job it depends on failed: {bad} (job "
                                          f"{index_of[bad]})"))
                    continue
                fut = client.submit(run_task, [_payload(j, records) for j in tasks[t]],
                                    retries=RETRIES,
                                    pure=False, key=f"neuralmls-task-{t}-{tasks[t][0].id}")
                futures[fut.key] = (t, fut)
                ac.add(fut)

    ac = as_completed([])
    while pending or futures:
        submit_ready(ac)
        if not futures:
            for t in sorted(pending):  # unreachable after validation; never lose a job
                for j in tasks[t]:
                    record(_failed(j, "dependencies never finished"))
            break
        try:
            fut = _next_done(client, ac, [f for _, f in futures.values()], worker_wait)
        except NoWorkers as exc:
            for t in sorted({t for t, _ in futures.values()} | pending):
                for j in tasks[t]:
                    record(_failed(j, str(exc)))
            for _, f in futures.values():
                f.cancel()
            break
        t, _ = futures.pop(fut.key)
        try:
            results = fut.result()
        except Exception as exc:  # KilledWorker after the retries, or a lost scheduler
            results = [_failed(j, _task_error(exc)) for j in tasks[t]]
        fut.release()
        del fut
        for res in results:
            (done_ids if res["status"] == "succeeded" else failed_ids).add(res["job"])
            record(res)


def cmd_batch(args, console):
    summary = run_batch(args.manifest, report=args.report, workers=args.workers,
                        scheduler=args.scheduler, output_root=args.output_root,
                        allow_outside=args.allow_outside, progress=not console.quiet,
                        worker_wait=args.worker_wait)
    console.result(summary.as_dict(), summary.text())
    if console.quiet and not console.json and summary.failures:
        print(summary.text().split("\n", 1)[1], file=sys.stderr, flush=True)
    return summary.exit_code
