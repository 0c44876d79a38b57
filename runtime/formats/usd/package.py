"""USDZ out: a deformed stage written as a flattened ``.usdz`` package.

The composed stage with its deformation is flattened into one crate layer (asset paths
stay anchored where they resolved: inside the input package or beside it) and packed by
pxr's own tools, ``UsdUtils.CreateNewARKitUsdzPackage``, which localises what the layer
references (textures) into the package. :func:`compliance_errors` runs
``UsdUtils.ComplianceChecker`` with the ARKit rules on a package (or, on a pxr without it,
its successor UsdValidation), so a caller can say that the output has no error the input
did not already have.
"""

from pathlib import Path

from ...errors import OutputError
from .stage import _pxr_first_line as _first_line, _pxr

PACKAGE_SUFFIX = ".usdz"


def is_package(path):
    return Path(path).suffix.lower() == PACKAGE_SUFFIX


def write_package(stage, tmp):
    """Flatten ``stage`` and pack it, with what it references, as the usdz ``tmp`` (a path
    in an atomic write's private folder)."""
    _, _, Tf, _, _, _ = _pxr()
    from pxr import UsdUtils
    tmp = Path(tmp)
    flat_path = tmp.with_name(tmp.stem + ".usdc")
    try:
        flat = stage.Flatten()
        _unpack_packaged_assets(flat, tmp.parent / "assets")
        if not flat.Export(str(flat_path)):
            raise OutputError(f"{tmp.name}: USD could not write the flattened layer")
        ok = UsdUtils.CreateNewARKitUsdzPackage(str(flat_path), str(tmp))
    except Tf.ErrorException as exc:
        raise OutputError(f"{tmp.name}: cannot write the package: {_first_line(exc)}") from None
    if not ok or not tmp.is_file():
        raise OutputError(f"{tmp.name}: UsdUtils could not write the package")
    flat_path.unlink(missing_ok=True)
    return True


def _unpack_packaged_assets(flat, folder):
    """Asset paths into another package (``in.usdz[0/albedo.png]``: the input's textures,
    as Flatten anchors them) re-pointed at copies of those files in ``folder``, so the
    packer localises them like any file (it cannot take a file out of a package)."""
    from pxr import Ar, UsdUtils
    resolver = Ar.GetResolver()
    copies = {}

    def unpack(path):
        if not path.endswith("]") or "[" not in path:
            return path
        if path not in copies:
            resolved = resolver.Resolve(path)
            asset = resolver.OpenAsset(resolved) if resolved else None
            if asset is None:
                return path
            name = Path(path[path.rindex("[") + 1:-1]).name or "asset"
            target = folder / str(len(copies)) / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(bytes(asset.GetBuffer()))
            copies[path] = target.as_posix()
        return copies[path]

    UsdUtils.ModifyAssetPaths(flat, unpack)


def compliance_errors(path, arkit=True):
    """The problems (list of str) pxr's checkers find in the package ``path``:
    ``UsdUtils.ComplianceChecker`` with the ARKit rules where this pxr has it; usd-core 26
    removed it for its successor, UsdValidation, whose every registered validator
    (the usdz package rules included) then runs; its errors and warnings are returned."""
    from pxr import Usd, UsdUtils
    if hasattr(UsdUtils, "ComplianceChecker"):
        checker = UsdUtils.ComplianceChecker(arkit=arkit, skipARKitRootLayerCheck=False)
        checker.CheckCompliance(str(path))
        return list(checker.GetErrors()) + list(checker.GetFailedChecks())
    from pxr import UsdValidation
    context = UsdValidation.ValidationContext(
        UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    problems = context.Validate(Usd.Stage.Open(str(path)))
    serious = (UsdValidation.ValidationErrorType.Error, UsdValidation.ValidationErrorType.Warn)
    return [f"{e.GetName()}: {e.GetMessage()}" for e in problems if e.GetType() in serious]
