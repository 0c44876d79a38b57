"""Batch manifests compiled into jobs: parsing, expansion, validation, dependencies.

Manifest (YAML or JSON; relative paths are relative to the manifest's folder)::

    defaults: {temperature: 1.0, mode: rigid}
    jobs:
      - train: {asset: chairs/a/model.obj, control_points: chairs/a/cp.json, output: rigs/a.rig}
      - deform: {rig: rigs/a.rig, asset: chairs/a/model.obj,
                 deformation: chairs/a/cp.json:paper, temperature: [0.5, 1.0, 2.0],
                 output: "out/a_{deformation}_T{temperature}.obj"}

- A list value expands into one job per value (several lists: every combination);
  ``prim`` and ``purpose`` are lists by nature and do not expand.
- ``output`` may use ``{deformation}``, ``{temperature}``, ``{mode}``, ``{asset}`` (file stem),
  ``{rig}`` (file stem) and ``{index}``, plain names only (no attribute or index access),
  with at most a short numeric format spec (``{index:04d}``, ``{temperature:.2f}``);
  expanded jobs must not share an output.
- Bounds: the manifest file is at most MAX_MANIFEST_BYTES, YAML anchors/aliases are
  refused (no "billion laughs"), the expanded job count (computed before expanding) is
  at most MAX_JOBS.
- A deform job whose rig is the output of a train job waits for that job.
- ``rig_sha256`` (deform) pins the rig to a digest you trust (``neuralmls inspect`` prints
  it; the sha256 of the .rig file works too): a rig that differs fails that job.
- ``require_source_asset: true`` (deform) fails the job when the asset is not the rig's
  source asset (``deform --require-source-asset``), instead of a warning.
- The whole manifest is validated before any work starts (exit 2 naming the job and
  field): unknown job kinds or fields, missing files, cycles, duplicate outputs, paths
  escaping the manifest's folder or the output root (unless ``allow_outside_paths``),
  deformation files that do not parse, deformation names a file does not hold and
  control-point names that neither the deformation file nor the rig knows (with the
  closest name: "did you mean"). A rig is consulted only where it already exists; a rig
  a train job writes is represented by that job's control-point file.

The executor (:mod:`neuralmls.batch`) runs the jobs this module returns.
"""

import difflib
import functools
import hashlib
import itertools
import json
import math
import os
import re
import string
from dataclasses import dataclass, field
from pathlib import Path

from neuralmls.runtime.atomic_io import check_path, file_keys, resolved, shown
from neuralmls.runtime.bounded_read import read_regular_file
from neuralmls.runtime.control_points import load_control_points, split_deformation_spec
from neuralmls.runtime.rig_format import MLS_MODES
from neuralmls.runtime.errors import NeuralMLSError, UsageError

JOB_FIELDS = {
    "train": {"asset", "control_points", "output", "steps", "seed", "lr", "confidence",
              "temperature", "mode", "prim", "purpose", "fourier_frequencies", "fourier_sigma",
              "objective"},
    "deform": {"rig", "asset", "deformation", "output", "temperature", "mode", "flatten",
               "prim", "purpose", "animate", "instancing", "rig_sha256",
               "require_source_asset"},
}
REQUIRED = {"train": ("asset", "control_points", "output"),
            "deform": ("rig", "asset", "deformation", "output")}
PATH_FIELDS = {"train": ("asset", "control_points"), "deform": ("rig", "asset")}
NO_EXPAND = {"prim", "purpose"}
MAX_MANIFEST_BYTES = 8 * 1024 * 1024
MAX_JOBS = 100_000  # after expansion; checked on the product of list lengths before expanding
# a format spec in an output template: optional zero-padding and width of 1-2 digits,
# optional precision of 1-2 digits, one numeric type (no fill characters, no nesting)
_FORMAT_SPEC = re.compile(r"^0?[1-9]?[0-9]?(\.[0-9]{1,2})?[dfgeE]?$")


class ManifestError(UsageError):
    """The manifest is invalid (exit code 2); nothing was run."""

    exit_code = 2


@dataclass
class Job:
    id: str
    index: int
    kind: str
    spec: dict  # resolved: absolute paths, expanded values
    output: str
    needs: list = field(default_factory=list)  # job ids this job waits for
    entry: int = None  # its position in the manifest's jobs list (index: after expansion)

    def inputs(self):
        """Input files of this job (for hashing)."""
        paths = [self.spec[f] for f in PATH_FIELDS[self.kind]]
        if self.kind == "deform":
            paths.append(self.spec["deformation_file"])
        return paths


def _yaml_loader():
    """PyYAML's safe loader, refusing anchors and aliases (an alias tree of a few hundred
    bytes expands to gigabytes)."""
    import yaml

    class NoAliasLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent) or (
                    self.check_event(yaml.NodeEvent) and self.peek_event().anchor is not None):
                mark = self.peek_event().start_mark
                raise ManifestError(f"YAML anchors and aliases are not supported (line "
                                    f"{mark.line + 1})")
            return super().compose_node(parent, index)

    return NoAliasLoader


def _load_manifest_file(path):
    p = Path(path)
    raw = read_regular_file(path, MAX_MANIFEST_BYTES, ManifestError, "manifest")
    text = raw.decode("utf-8", errors="replace")
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml
            data = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 (a SafeLoader)
        else:
            data = json.loads(text)
    except ImportError:
        raise ManifestError(f"{p}: YAML manifests need PyYAML (the 'batch' extra)") from None
    except ManifestError as exc:
        raise ManifestError(f"{p}: {exc}") from None
    except RecursionError:
        raise ManifestError(f"{p}: malformed manifest (nested too deeply)") from None
    except Exception as exc:  # yaml and json raise their own error types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ManifestError(f"{p}: malformed manifest ({first[:200]})") from None
    if not isinstance(data, dict) or not isinstance(data.get("jobs"), list) or not data["jobs"]:
        raise ManifestError(f"{p}: manifest needs a non-empty 'jobs' list")
    return data


@functools.lru_cache(maxsize=1 << 16)
def _realpath(path):
    """os.path.realpath, memoised while one manifest is validated (cleared per manifest):
    thousands of jobs share a few folders."""
    return os.path.realpath(path)


def _keys(path):
    return file_keys(path, realpath=_realpath)


def _inside(path, roots):
    path = resolved(path, _realpath)
    return any(path == r or path.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


def _stem(value):
    return Path(str(value)).stem


def _format_output(template, values, where):
    names = {"deformation": str(values.get("deformation", "")).rsplit(":", 1)[-1]
             if ":" in str(values.get("deformation", "")) else _stem(values.get("deformation", "")),
             "temperature": values.get("temperature", ""), "mode": values.get("mode", ""),
             "asset": _stem(values.get("asset", "")), "rig": _stem(values.get("rig", "")),
             "index": values["_index"]}
    known = ", ".join("{" + n + "}" for n in names)
    out = []
    try:
        for literal, name, spec, conversion in string.Formatter().parse(str(template)):
            out.append(literal)
            if name is None:
                continue
            if name not in names or conversion or not _FORMAT_SPEC.match(spec or ""):
                raise ValueError(f"{{{name}{'!' + conversion if conversion else ''}"
                                 f"{':' + spec if spec else ''}}}"[:60])
            out.append(format(names[name], spec or ""))
    except (ValueError, TypeError) as exc:
        raise ManifestError(f"{where}.output: bad placeholder in {shown(template)} ({exc}); "
                            f"known: {known}, plain names with at most a short numeric "
                            "format such as {index:04d}") from None
    return "".join(out)


def load_jobs(manifest_path, output_root=None, allow_outside=False):
    """Validate and expand a manifest -> list of Job (raises ManifestError)."""
    path = Path(manifest_path)
    _realpath.cache_clear()
    data = _load_manifest_file(path)
    base = path.resolve().parent
    out_root = Path(output_root).resolve() if output_root else base
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise ManifestError(f"{path}: 'defaults' must be a mapping")
    allow_outside = allow_outside or bool(data.get("allow_outside_paths"))
    jobs, outputs = [], {}
    for i, entry in enumerate(data["jobs"]):
        where = f"{path}: jobs[{i}]"
        if not isinstance(entry, dict) or len(entry) != 1:
            raise ManifestError(f"{where} must be one mapping like {{train: {{...}}}} or "
                                "{deform: {...}}")
        (kind, spec), = entry.items()
        if kind not in JOB_FIELDS:
            raise ManifestError(f"{where}: unknown job kind {kind!r} (train or deform)")
        if not isinstance(spec, dict):
            raise ManifestError(f"{where}.{kind} must be a mapping of fields")
        values = {k: v for k, v in defaults.items() if k in JOB_FIELDS[kind]}
        values.update(spec)
        unknown = sorted(set(spec) - JOB_FIELDS[kind])
        if unknown:
            raise ManifestError(f"{where}: unknown field(s) {', '.join(unknown)} for {kind} "
                                f"(known: {', '.join(sorted(JOB_FIELDS[kind]))})")
        for name in REQUIRED[kind]:
            if name not in values or values[name] in (None, "", []):
                raise ManifestError(f"{where}: missing field '{name}'")
        expand = [k for k, v in values.items() if isinstance(v, list) and k not in NO_EXPAND]
        count = math.prod(len(values[k]) for k in expand)
        if len(jobs) + count > MAX_JOBS:
            raise ManifestError(f"{where}: expands to {count:,} jobs "
                                f"({' x '.join(str(len(values[k])) for k in expand)}); a manifest "
                                f"may hold at most {MAX_JOBS:,}")
        combos = itertools.product(*[values[k] for k in expand]) if expand else [()]
        for combo in combos:
            v = dict(values, **dict(zip(expand, combo, strict=True)))
            v["_index"] = len(jobs)
            job = _resolve_job(kind, v, where, base, out_root, allow_outside, outputs)
            job.entry = i
            jobs.append(job)
    _link_dependencies(jobs, path)
    _check_outputs_are_not_inputs(jobs, path)
    _check_acyclic(jobs, path)
    _check_deformations(jobs, path)
    return jobs


def _resolve_job(kind, v, where, base, out_root, allow_outside, outputs):
    roots = [str(base), str(out_root)]
    spec = {}
    for k, value in v.items():
        if k == "_index":
            continue
        if k in PATH_FIELDS[kind] or k == "output" or k == "deformation":
            if not isinstance(value, str):
                raise ManifestError(f"{where}.{k} must be a path string, got {value!r}")
        spec[k] = value
    spec["output"] = _format_output(v["output"], v, where)
    for k in PATH_FIELDS[kind] + ("output", "deformation"):
        if k in spec:
            check_path(spec[k], lambda msg, k=k: ManifestError(f"{where}.{k}: {msg}"), "path")
    for k in PATH_FIELDS[kind] + ("output",):
        spec[k] = str((base / spec[k]) if not os.path.isabs(spec[k]) else Path(spec[k]))
    if kind == "deform":
        dpath, dname = split_deformation_spec(spec["deformation"], base=base)
        dpath = str(base / dpath)
        spec["deformation"] = dpath + (f":{dname}" if dname else "")
        spec["deformation_file"] = dpath
        if not allow_outside and not _inside(dpath, roots):
            raise ManifestError(f"{where}.deformation: {dpath} is outside the manifest's folder "
                                "(set allow_outside_paths: true to permit)")
        if not Path(dpath).is_file():
            raise ManifestError(f"{where}.deformation: {dpath} not found")
    for k in PATH_FIELDS[kind]:
        if not allow_outside and not _inside(spec[k], roots):
            raise ManifestError(f"{where}.{k}: {spec[k]} is outside the manifest's folder "
                                "(set allow_outside_paths: true to permit)")
    if not allow_outside and not _inside(spec["output"], [str(out_root)]):
        raise ManifestError(f"{where}.output: {spec['output']} escapes the output root {out_root}")
    blocker = _blocking_parent(spec["output"])
    if blocker:
        raise ManifestError(f"{where}.output: cannot create {spec['output']}: {blocker} is not a "
                            "folder")
    _check_format(kind, spec, where)
    if spec["output"] in outputs:
        raise ManifestError(f"{where}.output: {spec['output']} is also written by job "
                            f"{outputs[spec['output']]}")
    if "temperature" in spec:
        _check_temperature(spec["temperature"], where)
    if "mode" in spec and spec["mode"] not in MLS_MODES:
        raise ManifestError(f"{where}.mode: unknown mode {spec['mode']!r}")
    if "require_source_asset" in spec and not isinstance(spec["require_source_asset"], bool):
        raise ManifestError(f"{where}.require_source_asset must be true or false, got "
                            f"{spec['require_source_asset']!r}")
    if "rig_sha256" in spec:
        from neuralmls.runtime.rig_format import check_expected_digest
        try:
            spec["rig_sha256"] = check_expected_digest(spec["rig_sha256"])
        except UsageError as exc:
            raise ManifestError(f"{where}.rig_sha256: {exc}") from None
    if kind == "train":
        _check_train_settings(spec, where)
    outputs[spec["output"]] = v["_index"]
    digest = hashlib.sha256(json.dumps([kind, spec], sort_keys=True, default=str).encode())
    return Job(id=f"{kind}-{digest.hexdigest()[:12]}", index=v["_index"], kind=kind, spec=spec,
               output=spec["output"])


def _check_format(kind, spec, where):
    """ManifestError unless the asset's format is known, a deform output has a suffix it
    writes, and the scene options given are ones the format understands."""
    from neuralmls.runtime.formats import check_options, format_for

    from .service import asset_options
    try:
        fmt = format_for(spec["asset"])
        if kind == "deform":
            fmt.check_output(spec["output"])
        options = asset_options(spec.get("prim"), spec.get("purpose"),
                                spec.get("instancing", "transform"), spec.get("flatten"))
        check_options(fmt, options, animate=bool(spec.get("animate")))
    except UsageError as exc:
        raise ManifestError(f"{where}: {exc}") from None


TRAIN_SETTINGS = {"steps": "max_steps", "confidence": "target_confidence", "seed": "seed",
                  "lr": "lr", "fourier_frequencies": "fourier_frequencies",
                  "fourier_sigma": "fourier_sigma", "objective": "objective"}


def train_config(spec):
    """The TrainConfig of a train job's spec (needs the 'train' extra)."""
    from neuralmls.training import TrainConfig
    return TrainConfig(**{TRAIN_SETTINGS[k]: spec[k] for k in TRAIN_SETTINGS if k in spec})


def _check_train_settings(spec, where):
    """ManifestError for train settings outside ``TRAIN_LIMITS``, before anything runs.
    Without torch nothing is checked here: the job fails with the missing dependency."""
    try:
        config = train_config(spec)
    except ImportError:
        return
    from .service import check_train_config
    try:
        check_train_config(config)
    except UsageError as exc:
        hint = (" (YAML reads a number like 3e-4 as text: write 3.0e-4)"
                if any(isinstance(spec.get(k), str) for k in TRAIN_SETTINGS if k != "objective") else "")
        raise ManifestError(f"{where}.train: {exc}{hint}") from None


def _check_temperature(value, where):
    from neuralmls.runtime.rig import check_temperature
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ManifestError(f"{where}.temperature: must be a number, got {_short(value)}")
    try:
        check_temperature(value)
    except UsageError as exc:
        raise ManifestError(f"{where}.temperature: {exc}") from None


def _short(value, limit=60):
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _blocking_parent(output):
    """The first existing non-folder among the output's parents, or None."""
    for parent in Path(output).parents:
        if parent.exists():
            return None if parent.is_dir() else str(parent)
    return None


def _link_dependencies(jobs, path):
    """A job reading (as its rig or asset) a file another job writes waits for that job;
    files are matched as files, not as strings (``a/../b.rig`` is ``b.rig``)."""
    producer = {}
    for j in jobs:
        for key in _keys(j.output):
            producer.setdefault(key, j)
    for j in jobs:
        for f in PATH_FIELDS[j.kind]:
            src = next((producer[k] for k in _keys(j.spec[f]) if k in producer), None)
            if src is not None:
                if src.id not in j.needs:
                    j.needs.append(src.id)
            elif not Path(j.spec[f]).exists():
                raise ManifestError(f"{path}: jobs[{j.index}].{f}: {j.spec[f]} not found "
                                    "(and no job in the manifest writes it)")


def _check_acyclic(jobs, path):
    """ManifestError naming a dependency cycle, if any. Iterative depth-first search, so
    a chain of any length (a 1,500-job pipeline) is fine."""
    by_id = {j.id: j for j in jobs}
    state = {}  # id -> "active" | "done"
    for root in jobs:
        if state.get(root.id):
            continue
        state[root.id] = "active"
        stack = [(root, iter(root.needs))]
        while stack:
            job, deps = stack[-1]
            dep = next(deps, None)
            if dep is None:
                state[job.id] = "done"
                stack.pop()
                continue
            if state.get(dep) == "done":
                continue
            if state.get(dep) == "active":
                chain = [j.id for j, _ in stack]
                chain = chain[chain.index(dep):] + [dep]
                names = [f"jobs[{by_id[c].index}]" for c in chain]
                if len(names) > 8:
                    names = names[:4] + [f"... ({len(names) - 8} more)"] + names[-4:]
                raise ManifestError(f"{path}: dependency cycle {' -> '.join(names)}")
            state[dep] = "active"
            stack.append((by_id[dep], iter(by_id[dep].needs)))


def _check_outputs_are_not_inputs(jobs, path):
    """ManifestError when a job's output is a file some job reads, other than through a
    dependency (a train job's rig read by a deform job, an asset written for a later job):
    its own inputs, or a deformation or control-point file. Paths are compared as files
    (symlinks, hard links, '..' spellings)."""
    produced = {}
    for j in jobs:
        for key in _keys(j.output):
            produced.setdefault(key, j)
    for j in jobs:
        dependency_fields = {j.spec[f] for f in PATH_FIELDS[j.kind]}
        for p in j.inputs():
            keys = _keys(p)
            producer = next((produced[k] for k in keys if k in produced), None)
            if producer is None:
                continue
            if producer is j or p not in dependency_fields:
                raise ManifestError(
                    f"{path}: jobs[{producer.index}].output: {shown(producer.output)} would "
                    f"overwrite {shown(p)}, an input of jobs[{j.index}]")
    seen = {}
    for j in jobs:
        for key in _keys(j.output):
            other = seen.get(key)
            if other is not None and other is not j:
                raise ManifestError(f"{path}: jobs[{j.index}].output: {shown(j.output)} is the "
                                    f"same file as the output of jobs[{other.index}]")
            seen[key] = j


MAX_NAMES_LISTED = 30  # names listed in one validation message before "and N more"


def _names_listed(names, limit=MAX_NAMES_LISTED):
    """Sorted, quoted names for a one-line message, at most ``limit`` of them."""
    names = sorted(names)
    text = ", ".join(_short(n, 40) for n in names[:limit])
    return text + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _did_you_mean(name, candidates):
    """"; did you mean 'x'?" for the closest candidate (difflib), else ''."""
    close = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _as_written(path, base):
    """``path`` relative to the manifest's folder ``base`` when inside it (as a manifest
    spells it), else shortened for a one-line message."""
    rel = os.path.relpath(path, base)
    return shown(rel if not rel.startswith("..") else path)


def _deformation_problem(cpf, name, animate, reference, reference_label, base):
    """What keeps the deformation ``name`` of the parsed file ``cpf`` from resolving, as a
    one-line message, or None. ``reference``: the rig's control-point names when known
    (else None); ``reference_label`` names that rig in messages."""
    where = _as_written(cpf.path, base)
    chosen = cpf.deformations
    if animate and name:
        return f"animate uses every deformation of {where}; drop ':{name}'"
    if not chosen:
        return f"{where}: holds no deformations"
    if not animate:
        by_name = {d.name: d for d in cpf.deformations}
        if name is None and len(chosen) > 1:
            return (f"{where} holds {len(chosen)} deformations; name one as "
                    f"{Path(cpf.path).name}:NAME (one of: {_names_listed(by_name)})")
        if name is not None and name not in by_name:
            return (f"{where}: no deformation named {_short(name)}{_did_you_mean(name, by_name)} "
                    f"(available: {_names_listed(by_name)})")
        chosen = [by_name[name]] if name is not None else chosen
    own = cpf.names if cpf.k else None
    if own is not None and reference is not None and set(own) != set(reference):
        extra = sorted(set(own) - set(reference))
        missing = sorted(set(reference) - set(own))
        return (f"{where}: control-point names differ from {reference_label} (not in the rig: "
                f"{_names_listed(extra) or '-'}; missing: {_names_listed(missing) or '-'})")
    known = own if own is not None else reference
    if known is None:
        return None
    for d in chosen:
        if d.target_list is not None and len(d.target_list) != len(known):
            return (f"{where}: deformation {d.name!r} lists {len(d.target_list)} targets but "
                    f"there are {len(known)} control points")
        for kind, table in (("offsets", d.offsets), ("targets", d.targets)):
            unknown = sorted(set(table) - set(known))
            if unknown:
                more = f" (and {len(unknown) - 1} more unknown)" if len(unknown) > 1 else ""
                source = "the file" if own is not None else reference_label
                return (f"{where}: deformation {d.name!r} moves control point "
                        f"{_short(unknown[0])} (in {kind}), which {source} does not have"
                        f"{_did_you_mean(unknown[0], known)}{more} (known: "
                        f"{_names_listed(known)})")
    return None


def _check_deformations(jobs, path):
    """ManifestError when a deform job's deformation cannot resolve: its file does not
    parse, holds no deformation of that name, or moves control points that neither the
    file's own list nor the rig knows. The rig is read only where it exists and no job
    writes it; a rig that a train job writes is represented by that job's control-point
    file. A rig or training file that cannot be read is left to the job (it fails there,
    reported)."""
    trains = {j.id: j for j in jobs if j.kind == "train"}
    references, verdicts = {}, {}
    base = str(Path(path).resolve().parent)

    @functools.lru_cache(maxsize=64)  # parsed files (up to 64 MiB each) kept: a few
    def control_points(file, require_points):
        try:
            return load_control_points(file, require_points=require_points)
        except NeuralMLSError as exc:
            return exc

    def reference(job):
        """(names or None, label) of the rig ``job`` deforms."""
        train = next((trains[d] for d in job.needs if d in trains), None)
        if train is not None:
            key = ("train", train.spec["control_points"])
            label = (f"the rig's (jobs[{train.entry}] trains it from "
                     f"{_as_written(train.spec['control_points'], base)})")
        else:
            key = ("rig", job.spec["rig"])
            label = f"the rig's ({_as_written(job.spec['rig'], base)})"
        if key not in references:
            names = None
            if train is not None:
                cpf = control_points(key[1], True)
                names = cpf.names if not isinstance(cpf, Exception) else None
            elif Path(key[1]).is_file():
                from neuralmls.runtime.rig_format import read_rig
                try:
                    names = list(read_rig(key[1])[0]["control_points"]["names"])
                except NeuralMLSError:
                    names = None
            references[key] = names
        return references[key], label, key

    for j in jobs:
        if j.kind != "deform":
            continue
        file = j.spec["deformation_file"]
        name = j.spec["deformation"][len(file) + 1:] or None
        animate = bool(j.spec.get("animate"))
        names, label, key = reference(j)
        verdict_key = (file, name, animate, key)
        if verdict_key not in verdicts:
            cpf = control_points(file, False)
            verdicts[verdict_key] = (str(cpf) if isinstance(cpf, Exception) else
                                     _deformation_problem(cpf, name, animate, names, label,
                                                          base))
        if verdicts[verdict_key]:
            raise ManifestError(f"{path}: jobs[{j.entry}].deformation: {verdicts[verdict_key]}")


def check_report_path(report, manifest, jobs):
    """OutputError unless the report file is none of the manifest, an input or an output."""
    from neuralmls.runtime.atomic_io import check_outputs
    inputs = [manifest] + [p for j in jobs for p in j.inputs()] + [j.output for j in jobs]
    check_outputs([report], inputs)
