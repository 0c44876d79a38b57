"""Error classes for user-facing failures.

Every error a user can cause is a :class:`NeuralMLSError` subclass carrying the
process exit code the CLI returns for it. Messages are one line and name the
file and the problem.

=====  =====================  ==========================================================
code   class                  raised for
=====  =====================  ==========================================================
2      UsageError             bad command-line values (temperature <= 0, unknown mode...)
3      AssetError             a missing, unreadable or malformed asset (OBJ/PLY/XYZ/USD)
4      ControlPointError      malformed control-point or deformation JSON, unknown names
5      RigError               a missing, tampered, truncated or incompatible rig package
6      OutputError            an output that cannot be written, or would overwrite an input
7      TrainingError          training or export failed (e.g. ONNX parity check)
8      DependencyError        an optional dependency (torch, onnx) is not installed
=====  =====================  ==========================================================
"""

import importlib


def first_line(exc, limit=200):
    """The first line of an exception's text (its type's name when it has none), at most
    ``limit`` characters: a library's message quoted in one of ours."""
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:limit]


class NeuralMLSError(Exception):
    """Base class: a failure with a one-line message and an exit code."""

    exit_code = 1


class UsageError(NeuralMLSError, ValueError):
    """Also a ValueError, so API callers can catch bad arguments the usual way."""

    exit_code = 2


class AssetError(NeuralMLSError):
    """An asset that cannot be read or deformed: missing, not a regular file, malformed,
    out of range, or with nothing to deform (exit 3)."""

    exit_code = 3


class ControlPointError(NeuralMLSError):
    """Control points, a deformation or animated controls that cannot be used: malformed
    JSON or USD, unknown or duplicate names, coincident points (exit 4)."""

    exit_code = 4


class RigError(NeuralMLSError):
    """A rig (or a portable export, a weight cache's binding) that fails its format,
    limits or checksums (exit 5)."""

    exit_code = 5


class OutputError(NeuralMLSError):
    """An output that cannot be written, or that would overwrite an input; nothing is
    left behind (exit 6)."""

    exit_code = 6


class TrainingError(NeuralMLSError):
    """Training or its export failed (the ONNX-vs-torch parity check) (exit 7)."""

    exit_code = 7


class DependencyError(NeuralMLSError):
    """An optional dependency (an extra) that this use needs is not installed (exit 8)."""

    exit_code = 8


def require(message, *modules):
    """Import the optional dependencies ``modules`` (import names) and return them (the
    module itself for one name); DependencyError(message) when one cannot be imported."""
    try:
        found = [importlib.import_module(name) for name in modules]
    except ImportError:
        raise DependencyError(message) from None
    return found[0] if len(found) == 1 else found
