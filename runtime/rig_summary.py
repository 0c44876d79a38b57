"""The human-readable description of a rig's manifest (``neuralmls inspect``)."""

from .rig_manifest import _number


def manifest_summary(manifest, digest=None):
    """Human-readable multi-line description of a manifest (``neuralmls inspect``).

    digest : the rig's package digest, printed in full when given
    """
    cps = manifest["control_points"]
    lines = [
        f"NeuralMLS rig (format {manifest['format_version']}, "
        f"written by {manifest.get('created_by', '?')})",
        f"  space          {manifest.get('space', 'asset')}",
        f"  defaults       temperature {manifest['defaults']['temperature']:g}, "
        f"mode {manifest['defaults']['mode']}{_lock_text(manifest['defaults'])}",
        f"  normalisation  center {_fmt(manifest['normalization']['center'])}, "
        f"scale {manifest['normalization']['scale']:.6g}",
    ]
    model = manifest["model"]
    enc = model.get("encoding", {"type": "none"})
    enc_text = enc["type"] if enc.get("type") != "fourier" else (
        f"fourier (sigma {enc['sigma']:g}, {enc['frequencies']} frequencies)")
    lines.append(f"  model          {model.get('architecture', '?')}, encoding {enc_text}, "
                 f"opset {model.get('opset', '?')}, {model.get('bytes', 0) / 1e6:.1f} MB, "
                 f"sha256 {model['sha256'][:16]}...")
    if digest:
        lines.append(f"  rig sha256     {digest}"
                     + (" (computed: format 1 records only the model's)"
                        if manifest["format_version"] < 2 else ""))
    quant = model.get("quantization")
    if quant:
        lines.append(f"  quantised      {quant['type']}: {quant['speedup']:.2f}x faster weights, "
                     f"max |Δweight| {quant['max_abs_weight_difference']:.3g}, max deformation "
                     f"difference {100 * quant['max_deformation_difference_over_bbox_diagonal']:.3g}% "
                     "of the bounding-box diagonal")
    tr = manifest.get("training")
    if tr:  # a free-form record: each value shown only if it is what the trainer writes
        conf = _numbers(tr.get("confidence", [0]))
        lines.append(f"  training       {_shown(tr.get('objective', 'paper'))} objective, "
                     f"{_shown(tr.get('steps'))} steps (max {_shown(tr.get('max_steps'))}), "
                     f"lr {_shown(tr.get('lr'), 'g')}, seed {_shown(tr.get('seed'))}, final loss "
                     f"{_shown(tr.get('final_loss'), '.3g')}, min confidence "
                     f"{_shown(min(conf) if conf else None, '.3f')} at T = 1, "
                     f"{_shown(tr.get('seconds', 0), '.1f')} s"
                     + (" (stopped early)" if tr.get("stopped_early") is True else ""))
        if isinstance(tr.get("temperature_rule"), str):
            lines.append("  temperature    " + ("given (-t)" if tr.get("temperature_given") is True
                                              else f"rule: {_shown(tr['temperature_rule'])}"))
        if isinstance(tr.get("pose"), str):
            lines.append(f"  pose           {_line(tr['pose'])}")
        warnings = tr.get("warnings")
        lines.extend(f"  warning        {_line(w)}" for w in
                     (warnings if isinstance(warnings, list) else [])[:20] if isinstance(w, str))
    asset = manifest.get("asset")
    if asset:
        lines.append(f"  source asset   {asset.get('path')}: {asset.get('vertex_count')} points, "
                     f"bounds {_fmt(asset['bounds'][0])} .. {_fmt(asset['bounds'][1])}")
    lines.append(f"  control points ({len(cps['names'])}):")
    conf = _numbers((tr or {}).get("confidence")) or []
    width = max(len(n) for n in cps["names"])
    for i, (n, pos) in enumerate(zip(cps["names"], cps["positions"], strict=True)):
        extra = f"  confidence {conf[i]:.3f}" if conf and i < len(conf) else ""
        lines.append(f"    {i:3d} {n:<{width}}  {_fmt(pos)}{extra}")
    return "\n".join(lines)


def _shown(value, spec=None):
    """A free-form manifest value for the summary: with ``spec``, a number formatted by it
    (else '?'); without, a number, boolean, null or one-line string of <= 80 characters
    as Python prints it (else '?')."""
    if spec is not None:
        number = _number(value)
        return "?" if number is None else format(number, spec)
    if value is None or isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        return str(value) if _number(value) is not None else "?"
    if isinstance(value, str) and len(value) <= 80 and value.isprintable():
        return value
    return "?"


def _line(text, limit=300):
    """A free-form string of the record as one line of at most ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _numbers(value):
    """value as a list of floats if it is a list of finite JSON numbers, else None."""
    if not isinstance(value, list):
        return None
    out = [_number(v) for v in value]
    return None if any(v is None for v in out) else out


def _lock_text(defaults):
    lock = defaults.get("lock")
    form = lock["form"] if lock else "singular"
    radii = [r for r in (lock["radius"] if lock else defaults.get("lock_radius") or []) if r > 0]
    if not radii:
        return ""
    return (f", {form} lock radius {min(radii):.4g}"
            + (f"-{max(radii):.4g}" if max(radii) > min(radii) else ""))


def _fmt(v):
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"
