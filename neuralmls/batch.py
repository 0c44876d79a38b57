"""Batch jobs run on Dask: a manifest (:mod:`neuralmls.manifest`) of train/deform jobs,
resumable and failure-isolated.

Execution: deform jobs sharing a (rig, asset) pair run as one task, so a worker loads the
rig once and evaluates that asset's weights once for all its deformations and
temperatures. Tasks run on a Dask cluster: an embedded ``LocalCluster`` of worker
processes by default, or an existing scheduler (``tcp://host:8786``). A task whose worker
dies is retried on another worker (bounded); its jobs always end in the report, as
succeeded or failed. A report line (JSON) is appended per job as it finishes; a rerun
skips every job whose output exists and whose input and output hashes match its last
successful report line. A cluster that has had no worker for ``worker_wait`` seconds
(an existing scheduler nobody attached workers to, or workers that all died) fails the
jobs still to run with a message saying so, instead of waiting forever. Exit code: 0 all
succeeded, 1 some failed, 2 invalid manifest.
"""

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from neuralmls.runtime.atomic_io import remove_stale_temporaries
from neuralmls.runtime.bounded_read import read_regular_file
from neuralmls.runtime.errors import NeuralMLSError, OutputError, UsageError

from .manifest import check_report_path, load_jobs, train_config

RETRIES = 2
MAX_WORKERS = 1024  # local worker processes
WORKER_WAIT = 120.0  # seconds a cluster may have no worker before the jobs left fail
POLL = 1.0  # seconds between checks on the cluster's workers while nothing finishes


# --------------------------------------------------------------------------- running
def file_hash(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def input_hashes(job):
    out = {}
    for p in job.inputs():
        out[p] = file_hash(p) if Path(p).is_file() else None
    return out


def run_task(jobs_payload):
    """Run one task (a train job, or deform jobs sharing a rig and asset) on a worker.

    Returns a list of per-job result dicts; a failing job does not stop the others.
    """
    from neuralmls.runtime.cpu import tune_allocator
    tune_allocator()  # workers are processes of ours: same allocator settings as the CLI
    results = []
    rig = None
    for payload in jobs_payload:
        start = time.perf_counter()
        res = {"job": payload["id"], "kind": payload["kind"], "output": payload["output"],
               "index": payload["index"]}
        try:
            res["inputs"] = {p: file_hash(p) for p in payload["inputs"] if Path(p).is_file()}
            if payload["kind"] == "train":
                _run_train(payload["spec"])
            else:
                rig = _run_deform(payload["spec"], rig)
            res["status"] = "succeeded"
            res["output_sha256"] = file_hash(payload["output"])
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


def is_up_to_date(job, record):
    """Whether ``record`` (a report line) shows ``job`` done with its current inputs and
    output; any field of the wrong kind means no."""
    if not record or record.get("status") != "succeeded" or not Path(job.output).is_file():
        return False
    if record.get("output_sha256") != file_hash(job.output):
        return False
    recorded = record.get("inputs")
    if not isinstance(recorded, dict):
        return False
    return all(recorded.get(p) == h for p, h in input_hashes(job).items())


@dataclass
class BatchSummary:
    succeeded: int = 0
    failed: int = 0
    skipped: int = 0
    seconds: float = 0.0
    report: str = None

    @property
    def exit_code(self):
        return 1 if self.failed else 0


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
    todo = [j for j in jobs if not is_up_to_date(j, previous.get(j.id))]
    done_ids = {j.id for j in jobs} - {j.id for j in todo}
    summary.skipped = len(done_ids)
    for j in todo:
        try:
            Path(j.output).parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{j.output}: cannot create its folder ({exc.strerror or exc})") \
                from None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), initial=summary.skipped, desc="batch", unit="job")

    def record(res):
        with open(report, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(res, default=str) + "\n")
        if res["status"] == "succeeded":
            summary.succeeded += 1
        else:
            summary.failed += 1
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
            _execute(client, todo, done_ids, record, worker_wait)
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    if bar is not None:
        bar.close()
    _remove_stale_temporaries(jobs)
    summary.seconds = time.perf_counter() - start
    return summary


def _remove_stale_temporaries(jobs):
    """Temporary files of atomic writes whose worker was killed before the rename (every
    job has ended: none of them is being written)."""
    folders = {}
    for j in jobs:
        folders.setdefault(str(Path(j.output).parent), set()).add(Path(j.output).name)
    for folder, names in sorted(folders.items()):
        remove_stale_temporaries(folder, targets=names)


def _payload(job):
    return {"id": job.id, "kind": job.kind, "spec": job.spec, "output": job.output,
            "index": job.index, "inputs": job.inputs()}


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


def _execute(client, todo, done_ids, record, worker_wait=WORKER_WAIT):
    """Submit tasks in dependency order; record every job exactly once."""
    from distributed import as_completed
    tasks = group_tasks(todo)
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
                        record(_failed(j, "a job it depends on failed"))
                    continue
                fut = client.submit(run_task, [_payload(j) for j in tasks[t]], retries=RETRIES,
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
        for res in results:
            (done_ids if res["status"] == "succeeded" else failed_ids).add(res["job"])
            record(res)


def cmd_batch(args, console):
    summary = run_batch(args.manifest, report=args.report, workers=args.workers,
                        scheduler=args.scheduler, output_root=args.output_root,
                        allow_outside=args.allow_outside, progress=not console.quiet,
                        worker_wait=args.worker_wait)
    console.result({"succeeded": summary.succeeded, "failed": summary.failed,
                    "skipped": summary.skipped, "seconds": summary.seconds,
                    "report": summary.report},
                   f"{summary.succeeded} succeeded, {summary.failed} failed, {summary.skipped} "
                   f"skipped (up to date) in {summary.seconds:.1f} s; report: {summary.report}")
    return summary.exit_code
