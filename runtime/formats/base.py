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
transforms), and, for pieces without faces whose normals must follow the deformation,
those normals in the rig's space (the deform loop then turns the maps into the
deformation's Jacobian). ``accept`` maps the result back into the piece's own space.

Formats register in :mod:`neuralmls.runtime.formats`; callers never branch on them. The
deform loop is :func:`neuralmls.runtime.deform.deform_asset`.
"""

import os
from dataclasses import dataclass, field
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

    def given(self):
        """Names of the options that differ from their defaults."""
        return [name for name, default in (("prims", None), ("purposes", None),
                                           ("instancing", "transform"), ("flatten", False))
                if getattr(self, name) not in (default, (), [])]


OPTION_FLAGS = {"prims": "--prim", "purposes": "--purpose", "instancing": "--instancing",
                "flatten": "--flatten"}


@dataclass(frozen=True)
class FormatOption:
    """An option a format declares: the CLI makes the flag ``--<key>``, the batch manifest
    the job key ``<key>``; both check it with :func:`neuralmls.runtime.formats.check_options`.

    key : user-facing name ("prim"); field : the AssetOptions field it sets ("prims")
    help : one line for --help; verbs : the verbs that take it ("train", "deform")
    kind : "multi" (repeatable -> tuple), "choice" (one of ``choices``) or "flag" (bool)
    """

    key: str
    field: str
    help: str
    verbs: tuple
    kind: str
    choices: tuple = ()
    default: object = None


# Today's scene options (USD declares all four, glTF ``prim``); the CLI's help says which
# formats take each ("scenes (USD, glTF) only: ...").
SCENE_OPTIONS = (
    FormatOption("prim", "prims", "use only prims (glTF: nodes) whose path (or an ancestor's) "
                 "matches this fnmatch pattern (repeatable)",
                 ("train", "deform"), "multi"),
    FormatOption("purpose", "purposes", "use only prims of this purpose (repeatable)",
                 ("train", "deform"), "multi", choices=PURPOSES),
    FormatOption("instancing", "instancing", "move native instances rigidly at their root (default) or "
                 "de-instance them and deform their points",
                 ("deform",), "choice", choices=INSTANCING, default="transform"),
    FormatOption("flatten", "flatten", "write one self-contained flattened layer",
                 ("deform",), "flag", default=False),
)


@dataclass
class Sample:
    """One piece at one time, to be deformed as a whole.

    piece : str, the piece's name ("" for a one-piece file)
    time : float or None, the time code (None: the static/default value)
    points : (m, 3) float64 rest points in the rig's space
    accept : callable(moved (m, 3), maps (m, 3, 3)) handing the result back to the asset
    normals : (m, 3) float64 or None: rig-space normals of a piece without faces; the loop
        then passes maps whose normal transform follows the deformed surface (Jacobian)
    wants_maps : False when the piece has nothing the maps would change (no normals,
        no orientations): ``accept`` then gets None for them, and MLS skips them
    lazy_maps : True when the piece needs the maps at a few points at most (a mesh whose
        normals are refitted from its faces): ``accept`` then gets a callable
        ``maps(index) -> (len(index), 3, 3)`` (:class:`neuralmls.runtime.mls.PointMaps`)
        instead of the array, and MLS solves maps only for the points asked for
    """

    piece: str
    time: object
    points: np.ndarray
    accept: object
    normals: np.ndarray = None
    wants_maps: bool = True
    lazy_maps: bool = False


@dataclass
class Asset:
    """Base of every format's asset; subclasses fill these in when opened.

    path : the file opened
    points : (n, 3) float64 rest points of all pieces in the rig's space, concatenated
    pieces : [str] the deformable pieces' names, in the order of ``points``
    warnings : [str] found while reading (composition errors, ...)
    skipped : [(name, reason)] what could have deformed and will not
    empty_reason : why nothing deforms (one line), when ``pieces`` is empty
    """

    path: str
    points: np.ndarray = None
    pieces: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    empty_reason: str = None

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
    Subclasses set ``points`` and may override :meth:`point_normals`,
    :meth:`has_normals` and :meth:`refits_normals`; ``result`` holds the accepted
    (moved (n, 3), maps) for ``write``: maps (n, 3, 3), a callable index (m,) -> (m, 3, 3)
    (:class:`neuralmls.runtime.mls.PointMaps`, when :meth:`refits_normals`), or None."""

    def __init__(self, path):
        super().__init__(path=str(path), pieces=[""])
        self.result = None

    def point_normals(self):
        """(n, 3) normals that follow the Jacobian (a point cloud's), or None."""
        return None

    def has_normals(self):
        """Whether the file holds normals (else the deformation's maps are not needed)."""
        return True

    def refits_normals(self):
        """Whether the file's normals are refitted from its faces (then the maps are needed
        only where the refit is undefined, and are solved lazily)."""
        return False

    def samples(self, time=None):
        yield Sample("", None, self.points, self._accept, normals=self.point_normals(),
                     wants_maps=self.has_normals(), lazy_maps=self.refits_normals())

    def _accept(self, moved, maps):
        self.result = (moved, maps)


@dataclass(frozen=True)
class Format:
    """A registered file format.

    name : short name ("obj", "usd", ...)
    suffixes : lower-case suffixes it reads; writable : those it writes (default: same)
    opener : callable(path, AssetOptions) -> Asset
    options : AssetOptions fields it understands
    animates : whether it can hold several frames of targets (``--animate``)
    space : "asset" (the file's coordinates) or "world" (a scene's world space)
    prefetch : optional callable(path): start loading what reading ``path`` will need
        (compiled kernels for a large file) in the background
    declares : the FormatOption objects it understands (default: those of ``options``)
    """

    name: str
    suffixes: tuple
    opener: object
    writable: tuple = None
    options: tuple = ()
    animates: bool = False
    space: str = "asset"
    prefetch: object = None
    declares: tuple = ()

    def __post_init__(self):
        if not self.declares:
            object.__setattr__(self, "declares",
                               tuple(o for o in SCENE_OPTIONS if o.field in self.options))

    def open(self, path, options=None):
        options = options or AssetOptions()
        unknown = [o for o in options.given() if o not in self.options]
        if unknown:
            flags = ", ".join(OPTION_FLAGS[o] for o in unknown)
            raise UsageError(f"{path}: {flags} cannot be used with {self.name} files")
        if options.instancing not in INSTANCING:
            raise UsageError(f"instancing must be one of {', '.join(INSTANCING)}")
        if options.purposes:
            bad = sorted(set(options.purposes) - set(PURPOSES))
            if bad:
                raise UsageError(f"unknown purpose(s) {', '.join(bad)} "
                                 f"(one of {', '.join(PURPOSES)})")
        return self.opener(path, options)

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
