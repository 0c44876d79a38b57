"""Batch jobs run on Dask: a manifest (:mod:`neuralmls.manifest`) of train, deform and shot jobs,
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

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from neuralmls.runtime.atomic_io import remove_stale_temporaries, shown
from neuralmls.runtime.errors import NeuralMLSError, OutputError, UsageError

from .batch_records import (RECORD_FOLDER, _write_record, file_hash, is_up_to_date, matches,
                            read_record, read_report, record_path)
from .manifest import check_report_path, load_jobs, train_config
from .manifest_shots import CHUNK

RETRIES = 2
MAX_WORKERS = 1024  # local worker processes
WORKER_WAIT = 120.0  # seconds a cluster may have no worker before the jobs left fail
POLL = 1.0  # seconds between checks on the cluster's workers while nothing finishes
ERROR_CHARS = 300  # characters of a failed job's error in the run's summary
FAILURES_SHOWN = 20  # failed jobs named on the console (all of them in --json and the report)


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
                rig = RUNNERS[payload["kind"]](payload["spec"], rig)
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


def _run_train(spec, rig=None):
    from .service import train_rig
    train_rig(spec["asset"], spec["control_points"], spec["output"], train_config(spec),
              temperature=spec.get("temperature"), mode=spec.get("mode", "rigid"),
              prims=spec.get("prim"), purposes=spec.get("purpose"))
    return rig


def _task_rig(spec, rig):
    """The job's rig: the task's, when it is the same one, else loaded."""
    from . import service
    if rig is None or rig.path != spec["rig"] or spec.get("rig_sha256") not in (None, rig.sha256):
        rig = service.load_rig(spec["rig"], expect_sha256=spec.get("rig_sha256"))
    return rig


def _run_shot_chunk(spec, rig):
    from .shots import deform_shot_chunk
    rig = _task_rig(spec, rig)
    deform_shot_chunk(rig, spec)
    return rig


def _run_shot(spec, rig):
    from .shots import assemble_shot
    rig = _task_rig(spec, rig)
    assemble_shot(rig, spec)
    return rig


def _run_deform(spec, rig):
    """One deform job (any format) through the service; returns the rig, loaded once per
    task."""
    from . import service
    rig = _task_rig(spec, rig)
    options = service.asset_options(spec.get("prim"), spec.get("purpose"),
                                    spec.get("instancing", "transform"), spec.get("flatten"))
    service.deform(rig, spec["asset"], spec["deformation"], spec["output"],
                   temperature=spec.get("temperature"), mode=spec.get("mode"),
                   animate=bool(spec.get("animate")), options=options,
                   require_source_asset=bool(spec.get("require_source_asset")))
    return rig


RUNNERS = {"train": _run_train, "deform": _run_deform, CHUNK: _run_shot_chunk, "shot": _run_shot}


def group_tasks(jobs):
    """Tasks: deform jobs grouped by (rig, asset); every other job alone (a shot's chunks
    spread over the workers)."""
    tasks, groups = [], {}
    for j in jobs:
        if j.kind != "deform":
            tasks.append([j])
        else:
            key = (j.spec["rig"], j.spec["asset"])
            if key not in groups:
                groups[key] = []
                tasks.append(groups[key])
            groups[key].append(j)
    return tasks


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
    _check_run_settings(workers, worker_wait)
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


def _check_run_settings(workers, worker_wait):
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or not 1 <= workers <= MAX_WORKERS):
        raise UsageError(f"workers must be a whole number between 1 and {MAX_WORKERS}, "
                         f"got {workers!r}")
    if isinstance(worker_wait, bool) or not isinstance(worker_wait, (int, float)) or \
            not 0 < worker_wait <= 86400:
        raise UsageError(f"the wait for workers must be a number of seconds in (0, 86400], "
                         f"got {worker_wait!r}")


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
