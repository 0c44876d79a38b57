"""The one asset interface every file format implements.

An asset is opened once, says what deforms, takes the deformed points back and writes a
file of its own format, keeping everything else as it was::

    asset = open_asset("stage.usda", AssetOptions(prims=["/World/Car*"]))
    asset.points            # (n, 3) float64 rest points of every piece, in the rig's space
    asset.triangles()       # (t, 3) int64 indices into asset.points (empty: point cloud)
    for sample in asset.samples(time):      # time: None = the asset's own time samples
        moved, maps = ...                   # (m, 3) deformed points, (m, 3, 3) linear maps
        sample.accept(moved, maps)
    notes = asset.write("out.usda", info)   # [str]: what was done beyond positions

A *piece* is something deformable with its own map back to its file: an OBJ is one piece,
a USD stage one per prim, a glTF scene one per mesh primitive under its node. A *sample*
is one piece at one time: its rest points in the rig's space (through the piece's
transforms) and what else it needs (:class:`Needs`: nothing, the linear maps at a few
points, every point's map, or - for pieces without faces whose normals must follow the
deformation - the deformation's Jacobian at its normals). ``accept`` maps the result back
into the piece's own space.

A format declares the options it understands (:class:`FormatOption`: a key, the
:class:`AssetOptions` field it sets, one line of help, the verbs that take it); the CLI and
the batch manifest are built on those declarations and check them with
:func:`neuralmls.runtime.formats.check_options`.

Formats register in :mod:`neuralmls.runtime.formats`; callers never branch on them. The
deform loop is :func:`neuralmls.runtime.deform.deform_asset`.
"""

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..control_points import MAX_COORDINATE  # one bound for every coordinate read
from ..errors import AssetError, UsageError

PURPOSES = ("default", "render", "proxy", "guide")
INSTANCING = ("transform", "deinstance")


@dataclass(frozen=True)
class AssetOptions:
    """How to read and write a scene; a format rejects options it does not understand.

    prims : fnmatch patterns of piece paths to deform (USD prim paths, glTF node paths);
        a pattern matching an ancestor selects its subtree. None = everything.
    purposes : USD purposes to deform (subset of PURPOSES); None = all
    instancing : "transform" (move native instances rigidly) or "deinstance"
    flatten : write one self-contained file instead of an override layer
    """

    prims: tuple = None
    purposes: tuple = None
    instancing: str = "transform"
    flatten: bool = False

    FIELDS = ("prims", "purposes", "instancing", "flatten")

    def given(self):
        """Names of the fields that differ from their defaults."""
        return [f.name for f in fields(self)
                if getattr(self, f.name) not in (f.default, (), [])]


@dataclass(frozen=True)
class FormatOption:
    """One option a format understands, declared by the format (``Format.declares``).

    key : the user-facing name: the CLI flag is ``--<key>``, the batch-manifest key ``<key>``
    field : the :class:`AssetOptions` field it sets
    help : one line, shown by ``--help``
    verbs : the verbs that take it, e.g. ("train", "deform")
    kind : "multi" (repeatable: a tuple), "choice" (one of ``choices``), "flag" (bool)
    choices : the values allowed ("multi" and "choice"; empty: any)
    default : the value when not given
    """

    key: str
    field: str
    help: str
    verbs: tuple
    kind: str
    choices: tuple = ()
    default: object = None

    def check(self, value):
        """UsageError unless ``value`` (the field's value) is allowed."""
        if not self.choices or value in (None, self.default):
            return
        if self.kind == "choice" and value not in self.choices:
            raise UsageError(f"{self.key} must be one of {', '.join(self.choices)}")
        if self.kind == "multi":
            bad = sorted(set(value) - set(self.choices))
            if bad:
                raise UsageError(f"unknown {self.key}(s) {', '.join(bad)} "
                                 f"(one of {', '.join(self.choices)})")


@dataclass(frozen=True)
class Needs:
    """What a sample needs besides its moved points (one explicit value per sample).

    what : "nothing" (positions only: no maps are solved, ``accept`` gets None), "points"
        (the maps at a few points at most, e.g. where a mesh's refitted normals are
        undefined: ``accept`` gets a callable ``maps(index) -> (len(index), 3, 3)``,
        :class:`neuralmls.runtime.mls.PointMaps`, and MLS solves only those), "all" (every
        point's (m, 3, 3) map: normals turned by it, orientations), or "jacobian" (a piece
        without faces whose ``normals`` must follow the deformed surface: the maps passed
        are the deformation's Jacobian there)
    normals : (m, 3) float64 rig-space normals ("jacobian" only)
    """

    what: str
    normals: np.ndarray = None

    def __post_init__(self):
        if self.what not in ("nothing", "points", "all", "jacobian"):
            raise ValueError(f"Needs: unknown {self.what!r}")
        if (self.what == "jacobian") != (self.normals is not None):
            raise ValueError("Needs: normals go with 'jacobian', and only with it")

    @staticmethod
    def jacobian(normals):
        return Needs("jacobian", np.asarray(normals))


NOTHING, MAPS_AT_POINTS, ALL_MAPS = Needs("nothing"), Needs("points"), Needs("all")


@dataclass
class Sample:
    """One piece at one time, to be deformed as a whole.

    piece : str, the piece's name ("" for a one-piece file)
    time : float or None, the time code (None: the static/default value)
    points : (m, 3) float64 rest points in the rig's space
    accept : callable(moved (m, 3), maps) handing the result back to the asset; maps as
        ``needs`` says: None, a callable of point indices, or (m, 3, 3)
    needs : :class:`Needs`, what the piece needs besides its moved points
    """

    piece: str
    time: object
    points: np.ndarray
    accept: object
    needs: Needs = ALL_MAPS


@dataclass
class Asset:
    """Base of every format's asset; subclasses fill these in when opened.

    path : the file opened
    points : (n, 3) float64 rest points of all pieces in the rig's space, concatenated
    pieces : [str] the deformable pieces' names, in the order of ``points``
    warnings : [str] found while reading (composition errors, ...)
    skipped : [(name, reason)] what could have deformed and will not
    empty_reason : why nothing deforms (one line), when ``pieces`` is empty
    format : the :class:`Format` that opened it (set by :meth:`Format.open`)
    """

    path: str
    points: np.ndarray = None
    pieces: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    empty_reason: str = None
    format: object = None

    def triangles(self):
        """(t, 3) int64 triangles indexing ``points``; empty for point clouds."""
        return np.zeros((0, 3), dtype=np.int64)

    def inputs(self):
        """Every file the asset was read from (an output may replace none of them)."""
        return [self.path]

    def samples(self, time=None):
        """Yield the :class:`Sample` objects to deform for one frame (``time`` None: the
        static deformation, every piece at each of its own time samples)."""
        raise NotImplementedError

    def write(self, output, info):
        """Write the deformed asset to ``output`` atomically; returns notes (list of str).

        info : {"rig_sha256", "rig", "temperature", "mode", "frames": [time codes]}
        """
        raise NotImplementedError

    def details(self):
        """Format-specific facts for the report (JSON-able dict)."""
        return {}

    def describe(self):
        """A few words for the report's summary line ('' when nothing to add)."""
        return ""

    def pose(self):
        """Which pose ``points`` are at, in a few words, when the file could show another
        (a skinned asset: its skeleton's rest pose); None when the file holds one pose."""
        return None


def maps_at(maps, index):
    """(m, 3, 3) maps of the points ``index`` from an (n, 3, 3) array or a lazy
    ``maps(index)`` callable (:class:`neuralmls.runtime.mls.PointMaps`)."""
    return maps(index) if callable(maps) else maps[index]


class OnePieceAsset(Asset):
    """An asset that deforms as one piece: the whole file, in its own coordinates.
    Subclasses set ``points`` and may override :meth:`needs`; ``result`` holds the accepted
    (moved (n, 3), maps) for ``write``: maps as :meth:`needs` says (None, a callable index
    (m,) -> (m, 3, 3), :class:`neuralmls.runtime.mls.PointMaps`, or (n, 3, 3))."""

    def __init__(self, path, doc=None):
        """doc : the file's document (bytes <-> arrays): its ``positions`` are the points."""
        super().__init__(path=str(path), pieces=[""])
        self.result = None
        self.doc = doc
        if doc is not None:
            self.points = check_asset_points(doc.positions, path)

    def needs(self):
        """:class:`Needs` of the file's one piece (default: every point's map)."""
        return ALL_MAPS

    def samples(self, time=None):
        yield Sample("", None, self.points, self._accept, needs=self.needs())

    def _accept(self, moved, maps):
        self.result = (moved, maps)


@dataclass(frozen=True)
class Format:
    """A registered file format.

    name : short name ("obj", "usd", ...)
    suffixes : lower-case suffixes it reads; writable : those it writes (default: same)
    opener : callable(path, AssetOptions) -> Asset
    declares : the :class:`FormatOption` s it understands
    animates : whether it can hold several frames of targets (``--animate``)
    space : "asset" (the file's coordinates) or "world" (a scene's world space)
    prefetch : optional callable(path): start loading what reading ``path`` will need
        (compiled kernels for a large file) in the background
    """

    name: str
    suffixes: tuple
    opener: object
    writable: tuple = None
    declares: tuple = ()
    animates: bool = False
    space: str = "asset"
    prefetch: object = None

    @property
    def options(self):
        """The AssetOptions fields it understands."""
        return tuple(o.field for o in self.declares)

    def open(self, path, options=None):
        """The asset at ``path`` (``options`` checked first: see
        :func:`neuralmls.runtime.formats.check_options`); the asset knows its format."""
        from . import check_options
        options = options or AssetOptions()
        check_options(self, options, path=path)
        asset = self.opener(path, options)
        asset.format = self
        return asset

    def check_output(self, output):
        """UsageError unless ``output`` has a suffix this format writes."""
        suffix = Path(output).suffix.lower()
        writable = self.writable or self.suffixes
        if suffix not in writable:
            raise UsageError(f"{output}: output must be the same format as the input "
                             f"({self.name}: {', '.join(writable)}), got "
                             f"'{suffix or '(none)'}'")


UTF8_BOM = b"\xef\xbb\xbf"
LARGE_ASSET_BYTES = 8 << 20  # an OBJ, .xyz or PLY file this big holds >= ~100k points


def prefetch_mls(path):
    """Start loading the compiled MLS kernel in the background when ``path`` is a large
    OBJ/.xyz/PLY file (a Format's ``prefetch`` for readers without extension modules of
    their own: numba's loading beside pxr's can deadlock, so USD does its own)."""
    try:
        size = os.stat(path).st_size
    except (OSError, ValueError):
        return
    if size >= LARGE_ASSET_BYTES:
        from .. import mls
        mls.prefetch()


def prefetch_reader_and_mls(reader_prefetch):
    """A Format's ``prefetch``: a room's compiled reader (``reader_prefetch(path)``) and the
    MLS kernel, in the background, for a large file."""
    def prefetch(path):
        reader_prefetch(path)
        prefetch_mls(path)
    return prefetch


def split_bom(raw):
    """(prefix, body) of a text file's bytes: a leading UTF-8 byte-order mark (written by
    some Windows tools) is not part of the first line; writers put it back in front."""
    return (UTF8_BOM, raw[len(UTF8_BOM):]) if raw.startswith(UTF8_BOM) else (b"", raw)


def check_asset_points(points, path):
    """AssetError unless ``points`` is a non-empty finite array of sane magnitude."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        raise AssetError(f"{path}: no points")
    if not np.isfinite(pts).all():
        raise AssetError(f"{path}: {int((~np.isfinite(pts).all(axis=1)).sum())} point(s) are "
                         "NaN or infinite")
    big = float(np.abs(pts).max())
    if big > MAX_COORDINATE:
        raise AssetError(f"{path}: coordinate magnitude {big:.3g} is out of range "
                         f"(> {MAX_COORDINATE:g})")
    return pts


def fan_triangulate(sizes, corners):
    """Polygons given as sizes (f,) and flat corner indices -> triangles (t, 3) int."""
    sizes = np.asarray(sizes, dtype=np.int64)
    corners = np.asarray(corners, dtype=np.int64)
    keep = sizes >= 3
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])[keep]
    n_tri = sizes[keep] - 2
    if not len(n_tri):
        return np.zeros((0, 3), dtype=np.int64)
    first = np.repeat(starts, n_tri)
    offset = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    return np.stack([corners[first], corners[first + offset + 1], corners[first + offset + 2]],
                    axis=1)
