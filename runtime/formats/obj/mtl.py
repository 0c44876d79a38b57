"""Material libraries (``.mtl``) of an OBJ written to another folder.

An OBJ names its materials with ``mtllib file.mtl`` (relative to the OBJ's folder), and
an .mtl names its images with ``map_Kd``, ``bump``, ... Readers disagree on what those
image paths are relative to: Blender and most DCCs take the .mtl's folder, trimesh and
many loaders the OBJ's. When the deformed OBJ goes to another folder, a copy of each
material library is written beside it (``<output stem>.mtl``) with every relative file
reference that exists re-anchored to the output's folder, and the ``mtllib`` line names
that copy. The .mtl and the OBJ then share one folder, so both conventions find the
same files; nothing else in either file changes.
"""

import os
from pathlib import Path

from ...errors import AssetError

# statements of an .mtl whose last argument(s) name a file
FILE_STATEMENTS = ("bump", "disp", "decal", "refl", "norm")
MAX_MTL_BYTES = 64 << 20  # a larger "material library" is not copied (the line is kept)


def _is_file(path):
    """Path names an existing regular file (False for names the OS cannot take)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def _library(path):
    """A readable ``.mtl`` of sane size at ``path``, else None (the OBJ is untrusted)."""
    if path.suffix.lower() != ".mtl" or not _is_file(path) or not os.access(path, os.R_OK):
        return None
    return path if path.stat().st_size <= MAX_MTL_BYTES else None


def _relative(target, folder):
    return Path(os.path.relpath(target, folder)).as_posix()


def _file_suffix(tokens, base):
    """(start token index, path) of the longest trailing token run naming an existing
    file relative to ``base`` (filenames may hold spaces; options come first), or None."""
    for start in range(1, len(tokens)):
        name = " ".join(tokens[start:])
        if not os.path.isabs(name) and _is_file(Path(base) / name):
            return start, name
    return None


def rebase_mtl(text, source_folder, output_folder):
    """The .mtl ``text`` with relative file references that exist under
    ``source_folder`` rewritten relative to ``output_folder``."""
    lines = text.splitlines(keepends=True)
    for i, line in enumerate(lines):
        tokens = line.split()
        if not tokens:
            continue
        key = tokens[0].lower()
        if not (key.startswith("map_") or key in FILE_STATEMENTS):
            continue
        found = _file_suffix(tokens, source_folder)
        if found is None:
            continue
        start, name = found
        body = line.rstrip("\r\n")
        ending = line[len(body):]
        head = body[: body.rindex(name)] if body.endswith(name) else " ".join(tokens[:start]) + " "
        lines[i] = head + _relative(Path(source_folder) / name, output_folder) + ending
    return "".join(lines)


def material_libraries(lines, mtllib_lines, source, output):
    """Plan the material libraries of an OBJ written from ``source`` to ``output``.

    lines : the OBJ's lines; mtllib_lines : indices of its ``mtllib`` lines
    Returns ({line index: new line}, {copy path: (source .mtl path, new bytes)}); both
    empty when the output shares the input's folder or nothing needs to change.
    """
    src_dir, out_dir = Path(source).resolve().parent, Path(output).resolve().parent
    if src_dir == out_dir:
        return {}, {}
    found = []  # (line index, [(name, path)])
    for li in mtllib_lines:
        line = lines[li]
        rest = line.split(None, 1)[1].strip() if len(line.split(None, 1)) > 1 else ""
        names = [rest] if _library(src_dir / rest) else rest.split()
        libs = [(n, src_dir / n) for n in names if not os.path.isabs(n) and _library(src_dir / n)]
        if libs:
            found.append((li, names, libs))
    unique = sorted({path.resolve() for _, _, libs in found for _, path in libs})
    stem = Path(output).stem
    copy_of = {p: out_dir / (f"{stem}.mtl" if len(unique) == 1 else f"{stem}_{p.name}")
               for p in unique}
    replaced, copies = {}, {}
    for li, names, libs in found:
        renamed = dict((n, copy_of[p.resolve()].name) for n, p in libs)
        line = lines[li]
        body = line.rstrip("\r\n")
        replaced[li] = "mtllib " + " ".join(renamed.get(n, n) for n in names) + line[len(body):]
        for _, p in libs:
            copy = copy_of[p.resolve()]
            if copy not in copies:
                try:
                    text = p.read_bytes().decode("utf-8", errors="surrogateescape")
                except OSError:
                    raise AssetError(f"{p}: cannot read the material library") from None
                copies[copy] = (p, rebase_mtl(text, p.parent, out_dir)
                                .encode("utf-8", errors="surrogateescape"))
    return replaced, copies
