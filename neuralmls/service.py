"""The application's services: what the CLI verbs, batch jobs, the bench and the
evaluation do, as functions over paths (no argparse here).

    from neuralmls import service
    report = service.train_rig("chair.obj", "cp.json", "chair.rig")     # ExportReport
    rig = service.load_rig("chair.rig", cache_dir="cache/")
    name, report = service.deform(rig, "chair.obj", "cp.json:paper", "out.obj")

Every format goes through the same calls (:mod:`neuralmls.runtime.formats`); the
scene options (prims, purposes, instancing, flatten) are an
:class:`~neuralmls.runtime.formats.AssetOptions` that formats without scenes refuse
when given.
"""

import os
from importlib import resources
from pathlib import Path

import numpy as np

from neuralmls.runtime.errors import AssetError, DependencyError, UsageError


def asset_options(prims=None, purposes=None, instancing="transform", flatten=False):
    """AssetOptions from CLI/manifest values (lists or None)."""
    from neuralmls.runtime.formats import AssetOptions
    return AssetOptions(prims=tuple(prims) if prims else None,
                        purposes=tuple(purposes) if purposes else None,
                        instancing=instancing or "transform", flatten=bool(flatten))


def require_training():
    """(training, exporters) packages, or DependencyError naming the install command."""
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise DependencyError(
            f"training needs the 'train' extra ({exc.name} is not installed): "
            "pip install torch==2.13.0 && pip install 'neuralmls[train]'") from None
    from neuralmls import exporters, training
    return training, exporters


def load_surface(path, options=None):
    """The asset (any format) whose rest points and triangles a rig is trained on;
    AssetError when nothing in it deforms."""
    from neuralmls.runtime.formats import open_asset
    asset = open_asset(path, options)
    if not len(asset.points):
        raise AssetError(asset.empty_reason or f"{path}: no points")
    return asset


def train_rig(asset, control_points, output, config=None, temperature=None, mode="rigid",
              progress=False, prims=None, purposes=None):
    """Train on ``asset`` with ``control_points`` (a JSON path) and write a rig to ``output``.

    temperature : the rig's default temperature; None = the one the training chose
    prims, purposes : scene filters (USD), as for ``deform``
    Returns the exporter's ExportReport.
    """
    from neuralmls.runtime.atomic_io import check_outputs
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.runtime.formats import format_for

    check_outputs([output], [asset, control_points])
    training, exporters = require_training()
    config = config or training.TrainConfig()
    check_train_config(config)
    cpf = load_control_points(control_points)
    surface = load_surface(asset, asset_options(prims, purposes))
    triangles = surface.triangles()
    far = far_control_points(cpf.names, cpf.positions, surface.points, triangles)
    with training.torch_threads(config.threads or training.TRAINING_THREADS):
        result = training.train_weightnet(cpf.positions, surface.points, config,
                                          progress=progress, triangles=triangles)
    result.given_temperature = temperature
    result.pose = surface.pose()
    result.warnings = far
    return exporters.export_rig(result, output, cpf.names, cpf.positions, surface.points,
                                asset_path=os.path.basename(str(asset)),
                                temperature=result.default_temperature(), mode=mode,
                                space=format_for(asset).space)


FAR_FROM_SURFACE = 0.10  # a control point this share of the bounding-box diagonal off warns


def far_control_points(names, positions, points, triangles):
    """Warnings (list of str, at most one) when control points lie farther than
    ``FAR_FROM_SURFACE`` × the asset's bounding-box diagonal from its surface: placed on
    another pose (a skinned asset's animated frame instead of its rest pose), in another
    unit or with another up axis. The shared shapes' control points lie at most 4.2 % off.

    names : k str; positions : (k, 3); points : (n, 3) the asset's rest points
    triangles : (t, 3) int indices into points (empty: a point cloud)
    """
    from neuralmls.training.surface import surface_distances
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    diagonal = float(np.linalg.norm(np.ptp(pts, axis=0))) if len(pts) else 0.0
    if not diagonal > 0:
        return []
    ratio = surface_distances(positions, pts, triangles) / diagonal
    far = np.flatnonzero(ratio > FAR_FROM_SURFACE)
    if not len(far):
        return []
    from neuralmls.runtime.control_points import name_listing
    worst = int(far[np.argmax(ratio[far])])
    return [f"{len(far)} control point(s) lie far from the asset's surface (more than "
            f"{FAR_FROM_SURFACE:.0%} of its bounding-box diagonal: "
            f"{name_listing([names[i] for i in far])}; '{names[worst]}' is "
            f"{ratio[worst]:.0%} off): placed on another pose, in another unit or with "
            "another up axis?"]


def check_train_config(config):
    """UsageError unless the training settings are within ``TRAIN_LIMITS``."""
    from neuralmls.training import ConfigError
    try:
        config.validate()
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def prefetch(asset):
    """Start, in the background, what deforming ``asset`` will need (compiled readers and
    the MLS kernel for a large file: each format's ``prefetch``), so it overlaps loading
    the rig; unknown formats are left to the read."""
    from neuralmls.runtime.errors import NeuralMLSError
    from neuralmls.runtime.formats import format_for
    try:
        fmt = format_for(asset)
    except NeuralMLSError:
        return
    if fmt.prefetch is not None:
        fmt.prefetch(asset)


def load_rig(path, cache_dir=None, engine="auto", expect_sha256=None, cache=None, warn=None):
    """Rig.load with a weight cache folder (default: the per-user one; ``cache=False``
    none), an engine and a trusted digest; format notes go to ``warn(text)``."""
    from neuralmls.runtime import DEFAULT_CACHE, Rig, WeightCache
    from neuralmls.runtime.rig_format import rig_notes
    if cache is None:
        cache = WeightCache(directory=cache_dir) if cache_dir else DEFAULT_CACHE
    rig = Rig.load(path, cache=cache, engine=engine, expect_sha256=expect_sha256)
    for note in rig_notes(rig.manifest) if warn is not None else []:
        warn(f"{path}: {note}")
    return rig


def targets_of(rig, spec, animate=False, warn=None):
    """(deformation name or None, targets (k, 3) or None, frames or None) of a
    ``JSON[:NAME]`` deformation argument; ``animate`` reads every deformation of the file
    as a frame keyed by its ``time``."""
    from neuralmls.runtime.control_points import load_deformation, load_frames
    if animate:
        return None, None, load_frames(spec, rig.names, rig.control_points)
    notes = []
    deformation, targets = load_deformation(spec, rig.names, rig.control_points, warnings=notes)
    for note in notes if warn is not None else []:
        warn(note)
    return deformation.name, targets, None


def deform(rig, asset, spec, output, temperature=None, mode=None, animate=False, options=None,
           force=False, warn=None, require_source_asset=False):
    """Deform ``asset`` (any format) with the deformation ``spec`` (``JSON[:NAME]``) and
    write ``output``. Returns (deformation name or None, DeformReport).

    require_source_asset : an asset that is not the rig's source asset is an error
        (AssetError, nothing written) instead of a warning
    """
    from neuralmls.runtime.deform import deform_file
    name, targets, frames = targets_of(rig, spec, animate=animate, warn=warn)
    report = deform_file(rig, asset, targets, output, temperature=temperature, mode=mode,
                         force=force, frames=frames, options=options,
                         require_source_asset=require_source_asset)
    return name, report


def deformations(rig, control_points):
    """[(name, targets (k, 3))] of every deformation in the control-point file
    ``control_points``, resolved against the rig's control points."""
    from neuralmls.runtime.control_points import load_control_points
    cpf = load_control_points(control_points)
    return [(d.name, d.resolve(rig.names, rig.control_points, source=str(control_points)))
            for d in cpf.deformations]


def deform_to(rig, asset, targets, output, temperature=None, mode=None, options=None):
    """Deform ``asset`` so the rig's control points reach ``targets`` (k, 3) and write
    ``output``; the DeformReport."""
    from neuralmls.runtime.deform import deform_file
    return deform_file(rig, asset, targets, output, temperature=temperature, mode=mode,
                       options=options)


def make_folder(path):
    """``path`` as a folder (created with its parents if missing), or OutputError."""
    from neuralmls.runtime.errors import OutputError
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the folder ({exc.strerror or exc})") from None
    return out


# The optional compiled kernels (the 'fast' extra): what each does, and its module.
COMPILED_KERNELS = (
    ("mls", "rigid/similarity MLS solver (>= 100k points)", "neuralmls.runtime.mls_kernel"),
    ("normals", "normal refit sums (>= 1M face corners)", "neuralmls.runtime.normals"),
    ("text", "large OBJ/PLY/.xyz number writer and splicer (>= 16 MiB)",
     "neuralmls.runtime.formats.text_io_kernel"),
    ("obj", "large OBJ reader (>= 16 MiB)", "neuralmls.runtime.formats.obj.kernel"),
    ("ply", "ASCII PLY row reader (>= 16 MiB, or many list rows)",
     "neuralmls.runtime.formats.ply.kernel"),
    ("xyz", "large .xyz reader and writer (>= 16 MiB)", "neuralmls.runtime.formats.xyz.kernel"),
)


def compiled_kernels():
    """[{"name", "does", "active", "status"}] of the optional compiled kernels: each is
    loaded now (numba's import and the cached code, ~1-3 s once) and its self-test run;
    ``status`` is 'compiled (numba X)' or why the numpy path is used."""
    from importlib import import_module
    out = []
    for name, does, module in COMPILED_KERNELS:
        status = import_module(module).status()
        out.append({"name": name, "does": does, "active": status.startswith("compiled"),
                    "status": status})
    return out


def installation():
    """{"python", "packages": {distribution: version or None}}: the versions this
    installation runs with (read from the installed metadata; nothing is imported)."""
    import platform
    from importlib import metadata
    versions = {}
    for dist in ("numpy", "onnxruntime", "numba", "torch", "onnx", "usd-core", "pygltflib",
                 "trimesh"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {"python": platform.python_version(), "packages": versions}


def demo_paths():
    """(teapot OBJ, its control-point JSON), bundled with the package."""
    root = resources.files("neuralmls.data") / "teapot"
    return Path(str(root / "model.obj")), Path(str(root / "control_points.json"))


def demo_stage():
    """The bundled teapot as a one-mesh USD stage (``/Teapot/Body``: the OBJ's points and
    faces, no transforms), so the OBJ's control points apply to it as they are. (A rig
    trained on the OBJ still calls it another asset: pxr's world transform turns the OBJ's
    -0 coordinates into 0, which changes the fingerprint's float32 bytes.)"""
    return Path(str(resources.files("neuralmls.data") / "teapot" / "teapot.usda"))


__all__ = ["FAR_FROM_SURFACE", "asset_options", "check_train_config", "compiled_kernels",
           "deform", "deform_to", "deformations", "demo_paths", "demo_stage",
           "far_control_points", "installation", "load_rig", "load_surface", "make_folder",
           "prefetch", "require_training", "targets_of", "train_rig"]
