"""The control-point JSON: named control points and the deformations that move them.

Format (all coordinates in the asset's own space)::

    {
      "asset": "model.obj",
      "control_points": [{"name": "front_right_leg", "position": [x, y, z]}, ...],
      "deformations": [
        {"name": "paper", "offsets": {"front_right_leg": [dx, dy, dz], ...}},
        {"name": "pose",  "targets": {"front_right_leg": [x, y, z], ...}}
      ]
    }

A deformation moves control points either by ``offsets`` (target = position +
offset) or to absolute ``targets``; control points it does not name stay where they
are. ``targets`` may also be a list of k positions in control-point order. A file
holding only deformations (no ``control_points``), or a single deformation object
(``{"offsets": {...}}``), is accepted as a deformation file.
"""

import collections
import difflib
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .bounded_read import read_regular_file
from .errors import ControlPointError

MAX_CONTROL_POINTS = 1024  # the network's output layer has one logit per control point
MAX_FILE_BYTES = 64 * 1024 * 1024  # control-point / deformation JSON files are read whole
MAX_COORDINATE = 1e15  # |x| of every coordinate read: control points, targets, asset points
COINCIDENT_TOLERANCE = 1e-9  # relative to max(1, the larger coordinate magnitude of the pair)
# said when a deformation's control points do not match the rig's in count
WRONG_ONE = "the deformation, the rig or the asset may be the wrong one"
LISTED_NAMES = 50  # names listed in a message (sorted) before "and N more"


@dataclass(frozen=True)
class Deformation:
    """One named displacement set: ``offsets`` and/or ``targets`` keyed by name."""

    name: str
    offsets: dict = field(default_factory=dict)
    targets: dict = field(default_factory=dict)
    target_list: object = None  # (k, 3) float array in control-point order, or None

    def resolve(self, names, positions, source="deformation"):
        """Targets for every control point.

        names : list of k str
        positions : (k, 3) float, rest positions in the same order
        returns : (k, 3) float64 target positions
        """
        positions = np.asarray(positions, dtype=np.float64)
        targets = positions.copy()
        index = {n: i for i, n in enumerate(names)}
        if self.target_list is not None:
            if len(self.target_list) != len(names):
                raise ControlPointError(
                    f"{source}: deformation '{self.name}' lists {len(self.target_list)} "
                    f"targets but the rig has {len(names)} control points ({WRONG_ONE})")
            targets[:] = self.target_list
        for kind, table in (("offsets", self.offsets), ("targets", self.targets)):
            unknown = sorted(set(table) - set(index))
            if unknown:
                raise ControlPointError(
                    f"{source}: deformation '{self.name}' names unknown control point(s) "
                    f"{name_listing(unknown)} in {kind}{did_you_mean(unknown[0], names)} "
                    f"(known: {name_listing(names)})")
        both = sorted(set(self.offsets) & set(self.targets))
        if both:
            raise ControlPointError(
                f"{source}: deformation '{self.name}' gives both an offset and a target "
                f"for {name_listing(both)}")
        for n, v in self.targets.items():
            targets[index[n]] = v
        for n, v in self.offsets.items():
            targets[index[n]] = positions[index[n]] + np.asarray(v)
        big = np.abs(targets).max(axis=1) > MAX_COORDINATE
        if big.any():
            raise ControlPointError(
                f"{source}: deformation '{self.name}' moves control point "
                f"'{names[int(np.argmax(big))]}' to {np.abs(targets).max():.3g}, out of range "
                f"(> {MAX_COORDINATE:g})")
        return targets


@dataclass(frozen=True)
class ControlPointFile:
    """A parsed control-point JSON file."""

    path: str
    names: list
    positions: np.ndarray  # (k, 3) float64, or shape (0, 3) for deformation-only files
    deformations: list  # of Deformation
    asset: str = None

    @property
    def k(self):
        return len(self.names)

    def deformation(self, name=None):
        """The deformation called ``name`` (or the only one when ``name`` is None)."""
        if not self.deformations:
            raise ControlPointError(f"{self.path}: holds no deformations")
        if name is None:
            if len(self.deformations) == 1:
                return self.deformations[0]
            raise ControlPointError(
                f"{self.path}: holds {len(self.deformations)} deformations; pick one with "
                f"{self.path}:NAME (one of: {name_listing(d.name for d in self.deformations)})")
        for d in self.deformations:
            if d.name == name:
                return d
        known = [d.name for d in self.deformations]
        raise ControlPointError(
            f"{self.path}: no deformation named {_short(name, 40)}{did_you_mean(name, known)} "
            f"(available: {name_listing(known)})")


def _vec3(value, where):
    if (not isinstance(value, (list, tuple)) or len(value) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):
        raise ControlPointError(f"{where} must be a list of 3 numbers, got {_short(value)}")
    if not all(math.isfinite(c) for c in value):
        raise ControlPointError(f"{where} is not finite: {_short(value)}")
    if not all(abs(c) <= MAX_COORDINATE for c in value):
        raise ControlPointError(f"{where} is out of range (|x| > {MAX_COORDINATE:g}): "
                                f"{_short(value)}")
    return [float(c) for c in value]


def _short(value, limit=60):
    try:
        text = json.dumps(value) if not isinstance(value, str) else repr(value)
    except (ValueError, OverflowError):  # e.g. ints too long to print
        text = type(value).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def name_listing(names, limit=LISTED_NAMES):
    """'a', 'b', ... and 12 more: the names sorted, at most ``limit`` of them, for
    one-line messages."""
    names = sorted(names)
    shown = ", ".join(_short(n, 40) for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def did_you_mean(name, known):
    """"; did you mean 'paper'?" for the closest of the ``known`` names to a misspelled
    ``name`` (difflib's ratio >= 0.6), or "" when none is close."""
    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=0.6)
    return f"; did you mean {_short(close[0], 40)}?" if close else ""


def _reject_constant(token):
    raise ValueError(f"non-finite number {token}")


def read_json(path, what="control-point file"):
    """Parse a JSON file strictly (no NaN/Infinity); one-line errors naming the file.

    Only regular files of at most MAX_FILE_BYTES are read (FIFOs, devices and
    directories are refused without blocking)."""
    p = path
    raw = read_regular_file(path, MAX_FILE_BYTES, ControlPointError, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ControlPointError(f"{p}: {what} is not UTF-8 text") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ControlPointError(
            f"{p}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except ValueError as exc:
        raise ControlPointError(f"{p}: malformed JSON: {exc}") from None
    except RecursionError:
        raise ControlPointError(f"{p}: malformed JSON: nested too deeply") from None
    finally:
        del raw


def _parse_deformation(entry, where):
    if not isinstance(entry, dict):
        raise ControlPointError(f"{where} must be an object, got {_short(entry)}")
    name = entry.get("name", "deformation")
    if not isinstance(name, str) or not name:
        raise ControlPointError(f"{where}.name must be a non-empty string")
    if "offsets" not in entry and "targets" not in entry:
        raise ControlPointError(f"{where} ('{name}') has neither 'offsets' nor 'targets'")
    tables = {}
    target_list = None
    for kind in ("offsets", "targets"):
        table = entry.get(kind, {})
        if kind == "targets" and isinstance(table, list):
            target_list = np.array([_vec3(v, f"{where}.targets[{i}]")
                                    for i, v in enumerate(table)], dtype=np.float64)
            table = {}
        if not isinstance(table, dict):
            raise ControlPointError(
                f"{where}.{kind} must be an object mapping control-point names to [x, y, z]")
        tables[kind] = {n: _vec3(v, f"{where}.{kind}['{n}']") for n, v in table.items()}
    return Deformation(name=name, offsets=tables["offsets"], targets=tables["targets"],
                       target_list=target_list)


def parse_control_points(data, path="<control points>", require_points=True):
    """Validate parsed JSON ``data`` and return a :class:`ControlPointFile`."""
    if not isinstance(data, dict):
        raise ControlPointError(f"{path}: top level must be a JSON object")
    names, positions = [], []
    raw = data.get("control_points")
    if raw is None:
        if require_points:
            raise ControlPointError(f"{path}: missing 'control_points'")
        raw = []
    if not isinstance(raw, list):
        raise ControlPointError(f"{path}: 'control_points' must be a list")
    if require_points and not raw:
        raise ControlPointError(f"{path}: 'control_points' is empty")
    if len(raw) > MAX_CONTROL_POINTS:
        raise ControlPointError(f"{path}: {len(raw)} control points; at most "
                                f"{MAX_CONTROL_POINTS} are supported")
    for i, cp in enumerate(raw):
        where = f"{path}: control_points[{i}]"
        if not isinstance(cp, dict):
            raise ControlPointError(f"{where} must be an object with 'name' and 'position'")
        name = cp.get("name")
        if not isinstance(name, str) or not name:
            raise ControlPointError(f"{where}.name must be a non-empty string")
        if "position" not in cp:
            raise ControlPointError(f"{where} ('{name}') has no 'position'")
        names.append(name)
        positions.append(_vec3(cp["position"], f"{where}.position"))
    seen = {}
    for i, n in enumerate(names):
        if n in seen:
            raise ControlPointError(f"{path}: duplicate control-point name '{n}'")
        seen[n] = i
    pos = np.array(positions, dtype=np.float64).reshape(-1, 3)
    _check_distinct(names, pos, path)

    if "offsets" in data or "targets" in data:  # a single deformation object
        deformations = [_parse_deformation(data, f"{path}: deformation")]
    else:
        raw_defs = data.get("deformations", [])
        if not isinstance(raw_defs, list):
            raise ControlPointError(f"{path}: 'deformations' must be a list")
        deformations = [_parse_deformation(d, f"{path}: deformations[{i}]")
                        for i, d in enumerate(raw_defs)]
        counts = collections.Counter(d.name for d in deformations)
        dup = sorted(n for n, c in counts.items() if c > 1)
        if dup:
            raise ControlPointError(f"{path}: duplicate deformation name(s) {name_listing(dup)}")
    asset = data.get("asset") if isinstance(data.get("asset"), str) else None
    return ControlPointFile(path=str(path), names=names, positions=pos,
                            deformations=deformations, asset=asset)


def coincident_pair(pos, tolerance=COINCIDENT_TOLERANCE, block=256):
    """The first pair (i, j), i < j, of points closer than the coincidence tolerance, or None.

    pos : (k, 3) float64. Points i and j coincide when their Chebyshev distance
    max |p_i - p_j| is at most ``tolerance * max(1, max |p_i|, max |p_j|)``: a bound
    relative to the pair's own magnitude (where float resolution lives), so one far-away
    point does not change the verdict for the others. Exact all-pairs test, blocked:
    O(k^2) arithmetic in (block, k, 3) pieces; k is at most MAX_CONTROL_POINTS.
    """
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    k = len(pos)
    scale = np.maximum(1.0, np.abs(pos).max(axis=1)) if k else np.zeros(0)
    for lo in range(0, k, block):
        part = pos[lo:lo + block]
        dist = np.abs(part[:, None, :] - pos[None, :, :]).max(axis=2)  # (b, k)
        tol = tolerance * np.maximum(scale[lo:lo + block, None], scale[None, :])
        rows = np.arange(lo, lo + len(part))[:, None]
        hit = (dist <= tol) & (np.arange(k)[None, :] > rows)
        if hit.any():
            i, j = np.argwhere(hit)[0]
            return int(lo + i), int(j)
    return None


def _check_distinct(names, pos, path):
    pair = coincident_pair(pos)
    if pair is not None:
        a, b = names[pair[0]], names[pair[1]]
        raise ControlPointError(f"{path}: control points '{a}' and '{b}' are at the same "
                                "position (each control point needs its own place)")


def load_control_points(path, require_points=True):
    """Read and validate a control-point JSON file."""
    return parse_control_points(read_json(path), path=str(path), require_points=require_points)


def split_deformation_spec(spec, base=None):
    """Split ``path[:name]`` into (path, name or None).

    A path that exists as given (relative to ``base``, default the working folder) is
    taken whole, so paths containing ':' work.
    """
    if os.path.exists(os.path.join(base, spec) if base else spec) or ":" not in spec:
        return spec, None
    path, name = spec.rsplit(":", 1)
    return path, (name or None)


def load_deformation(spec, names, positions, warnings=None):
    """Targets (k, 3) for the deformation named by ``spec`` (``path[:name]``).

    names, positions : the rig's control points, which the deformation must match.
    warnings : optional list; gets a message when the file's control-point positions
        differ from the rig's (offsets are always applied to the rig's positions).
    Returns (Deformation, targets).
    """
    path, name = split_deformation_spec(spec)
    cpf = load_control_points(path, require_points=False)
    if cpf.k and cpf.k != len(names):
        raise ControlPointError(
            f"{path}: defines {cpf.k} control points but the rig has {len(names)} "
            f"({WRONG_ONE})")
    if cpf.k and set(cpf.names) != set(names):
        missing = sorted(set(names) - set(cpf.names))
        extra = sorted(set(cpf.names) - set(names))
        hint = did_you_mean(extra[0], missing) if extra and missing else ""
        raise ControlPointError(
            f"{path}: control-point names differ from the rig's "
            f"(not in the rig: {name_listing(extra) or '-'}{hint}; missing: "
            f"{name_listing(missing) or '-'})")
    if cpf.k and warnings is not None:
        rig_pos = np.asarray(positions, dtype=np.float64)
        index = {n: i for i, n in enumerate(cpf.names)}
        file_pos = cpf.positions[[index[n] for n in names]]
        gap = np.linalg.norm(file_pos - rig_pos, axis=1)
        extent = float(np.ptp(rig_pos, axis=0).max()) if len(rig_pos) > 1 else 1.0
        if gap.max() > 1e-6 * max(extent, 1e-12):
            worst = names[int(np.argmax(gap))]
            warnings.append(f"{path}: control-point positions differ from the rig's (up to "
                            f"{gap.max():.3g}, at '{worst}'); offsets are applied to the rig's "
                            "positions")
    deformation = cpf.deformation(name)
    return deformation, deformation.resolve(names, positions, source=path)


def load_frames(spec, names, positions):
    """Frames for ``--animate``: a deformation file whose deformations carry a ``time``.

    Returns [(time code, (k, 3) targets)] sorted by time.
    """
    path, name = split_deformation_spec(spec)
    if name:
        raise ControlPointError(f"{spec}: --animate uses every deformation in the file; "
                                "drop ':NAME'")
    data = read_json(path)
    raw = data.get("deformations") if isinstance(data, dict) else None
    if not isinstance(raw, list) or not raw:
        raise ControlPointError(f"{path}: --animate needs a 'deformations' list with a 'time' "
                                "on each")
    cpf = parse_control_points(data, path=str(path), require_points=False)
    if cpf.k and set(cpf.names) != set(names):
        raise ControlPointError(f"{path}: control-point names differ from the rig's")
    frames = []
    for i, (entry, deformation) in enumerate(zip(raw, cpf.deformations, strict=True)):
        tc = entry.get("time") if isinstance(entry, dict) else None
        if not isinstance(tc, (int, float)) or isinstance(tc, bool) or not math.isfinite(tc):
            raise ControlPointError(f"{path}: deformations[{i}] ('{deformation.name}') needs a "
                                    "finite numeric 'time' (time code) for --animate")
        frames.append((float(tc), deformation.resolve(names, positions, source=str(path))))
    times = [f[0] for f in frames]
    if len(set(times)) != len(times):
        raise ControlPointError(f"{path}: two deformations share a time code")
    return sorted(frames, key=lambda f: f[0])
