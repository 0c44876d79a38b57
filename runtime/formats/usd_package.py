"""USDZ out: a deformed stage written as a flattened ``.usdz`` package.

The composed stage with its deformation is flattened into one crate layer (asset paths
stay anchored where they resolved: inside the input package or beside it) and packed by
pxr's own tools, ``UsdUtils.CreateNewARKitUsdzPackage``, which localises what the layer
references (textures) into the package. :func:`compliance_errors` runs
``UsdUtils.ComplianceChecker`` with the ARKit rules on a package, so a caller can say that
the output has no error the input did not already have.
"""

from pathlib import Path

from ..errors import OutputError
from .usd_stage import _first_line, _pxr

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
        if not flat.Export(str(flat_path)):
            raise OutputError(f"{tmp.name}: USD could not write the flattened layer")
        ok = UsdUtils.CreateNewARKitUsdzPackage(str(flat_path), str(tmp))
    except Tf.ErrorException as exc:
        raise OutputError(f"{tmp.name}: cannot write the package: {_first_line(exc)}") from None
    if not ok or not tmp.is_file():
        raise OutputError(f"{tmp.name}: UsdUtils could not write the package")
    flat_path.unlink(missing_ok=True)


def compliance_errors(path, arkit=True):
    """The errors (list of str) UsdUtils.ComplianceChecker finds in ``path``, ARKit rules on."""
    from pxr import UsdUtils
    checker = UsdUtils.ComplianceChecker(arkit=arkit, skipARKitRootLayerCheck=False)
    checker.CheckCompliance(str(path))
    return list(checker.GetErrors()) + list(checker.GetFailedChecks())
