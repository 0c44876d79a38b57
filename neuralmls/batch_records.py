"""Completion records and reports of batch jobs: what makes a rerun (and a task Dask
recomputes) skip a job already done (see :mod:`neuralmls.batch`).

A completion record (``<output root>/.neuralmls-batch/<hash of the output>.json``) is
written atomically by the worker for each job that succeeded: job id, input files and
their sha256, output and its sha256. Records and report lines are untrusted: anything
malformed reads as "not done".
"""

import hashlib
import json
import os
import time
from pathlib import Path

from neuralmls.runtime.atomic_io import atomic_write_text
from neuralmls.runtime.bounded_read import read_regular_file
from neuralmls.runtime.errors import NeuralMLSError, OutputError

RECORD_FOLDER = ".neuralmls-batch"  # completion records, in the output root
RECORD_FORMAT = "neuralmls-batch-record"
RECORD_VERSION = 1
RECORD_LIMIT = 1 << 20  # bytes of a completion record read back (a few hundred in practice)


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
