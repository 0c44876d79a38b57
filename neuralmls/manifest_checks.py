"""Checks of a batch manifest's deformations (see :mod:`neuralmls.manifest`): every deform
job's deformation must resolve before any work starts, with the closest name when one is
misspelt."""

import difflib
import functools
import os
from pathlib import Path

from neuralmls.runtime.atomic_io import shown
from neuralmls.runtime.control_points import load_control_points
from neuralmls.runtime.errors import NeuralMLSError, UsageError


class ManifestError(UsageError):
    """The manifest is invalid (exit code 2); nothing was run."""

    exit_code = 2


def _short(value, limit=60):
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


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
