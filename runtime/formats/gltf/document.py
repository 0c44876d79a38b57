"""glTF 2.0 containers: the JSON and binary chunks of a ``.gltf``/``.glb``, its buffers, and
typed reads of its accessors, with every index, offset, count and URI checked (the file
is untrusted: a malformed one is one :class:`AssetError` line, and nothing is read beyond
what the files on disk hold).

pygltflib parses the container (GLB chunks, the JSON into typed objects); the JSON is also
kept as read (``Document.raw``) so that the writer changes only what it must and every
property pygltflib does not model (extensions, extras, unknown keys) is kept as it was.
"""

import base64
import binascii
import json
import os
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from ...bounded_read import read_regular_file
from ...errors import AssetError, first_line, require

MAX_FILE_BYTES = 2 << 30  # a .glb, a .gltf or one external buffer (GLB lengths are 32-bit)
MAX_JSON_BYTES = 256 << 20
GLB_MAGIC, GLB_JSON, GLB_BIN = b"glTF", 0x4E4F534A, 0x004E4942
COMPONENT_TYPES = {5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
                   5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4")}
FLOAT = 5126
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
ARRAY_BUFFER = 34962
# extensions whose geometry this reader cannot decode (refused, never half-deformed)
COMPRESSION = {"KHR_draco_mesh_compression": "Draco-compressed",
               "EXT_meshopt_compression": "meshopt-compressed",
               "KHR_meshopt_compression": "meshopt-compressed"}


@dataclass
class Document:
    """A parsed glTF file.

    path : the file read; folder : where its relative URIs resolve
    gltf : pygltflib.GLTF2, the typed view (read only)
    raw : dict, the JSON as read (the writer edits a copy)
    buffers : [bytes] the data of each buffer (GLB chunk, data: URI or file)
    buffer_files : {index: Path} buffers read from external files
    glb : whether the file is binary
    """

    path: Path
    folder: Path
    gltf: object = field(repr=False)
    raw: dict = field(repr=False)
    buffers: list = field(default_factory=list, repr=False)
    buffer_files: dict = field(default_factory=dict)
    glb: bool = False

    def error(self, what):
        return AssetError(f"{self.path}: {what}")

    # ------------------------------------------------------------------ JSON access
    def items(self, key):
        value = self.raw.get(key, [])
        if not isinstance(value, list):
            raise self.error(f"'{key}' is not an array")
        return value

    def item(self, key, index, what=None):
        """The JSON object ``raw[key][index]``, checking the index and its type."""
        items = self.items(key)
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(items):
            raise self.error(f"{what or key} index {index!r} is out of range "
                             f"({len(items)} {key})")
        if not isinstance(items[index], dict):
            raise self.error(f"{key}[{index}] is not an object")
        return items[index]

    def image_files(self):
        """[Path] the external image files the document names (checked at load)."""
        return [self.folder / unquote(img["uri"]) for img in self.items("images")
                if isinstance(img, dict) and isinstance(img.get("uri"), str)
                and not img["uri"].startswith("data:")]

    # ------------------------------------------------------------------ accessors
    def accessor_layout(self, index):
        """(accessor dict, dtype, width, buffer index or None, byte offset, stride): where
        accessor ``index`` lies, checked against its buffer view and buffer."""
        acc = self.item("accessors", index, "accessor")
        where = f"accessor {index}"
        ctype = acc.get("componentType")
        dtype = COMPONENT_TYPES.get(ctype) if isinstance(ctype, int) else None
        if dtype is None:
            raise self.error(f"{where}: unknown componentType {ctype!r}")
        width = WIDTHS.get(acc.get("type")) if isinstance(acc.get("type"), str) else None
        if width is None:
            raise self.error(f"{where}: unknown type {acc.get('type')!r}")
        count = _int(acc.get("count"), self, f"{where}: count", minimum=1)
        if "bufferView" not in acc:
            return acc, dtype, width, None, 0, 0
        view_index = acc["bufferView"]
        view = self.item("bufferViews", view_index, f"{where}: bufferView")
        elem = dtype.itemsize * width
        stride = elem
        if "byteStride" in view:
            stride = _int(view["byteStride"], self, f"bufferView {view_index}: byteStride",
                          minimum=4)
        if stride < elem or stride > 252 or stride % dtype.itemsize:
            raise self.error(f"bufferView {view_index}: byteStride {stride} does not fit "
                             f"{where} ({elem} bytes per element)")
        offset = _int(acc.get("byteOffset", 0), self, f"{where}: byteOffset")
        buffer, start, length = self.view_span(view_index)
        if offset % dtype.itemsize:
            raise self.error(f"{where}: byteOffset {offset} is not a multiple of "
                             f"{dtype.itemsize}")
        if offset + stride * (count - 1) + elem > length:
            raise self.error(f"{where}: {count} element(s) of {elem} bytes (stride {stride}) "
                             f"from byte {offset} overrun bufferView {view_index} "
                             f"({length} bytes)")
        return acc, dtype, width, buffer, start + offset, stride

    def view_span(self, index):
        """(buffer index, start byte, byte length) of bufferView ``index``, in range."""
        view = self.item("bufferViews", index, "bufferView")
        buffer = view.get("buffer")
        self.item("buffers", buffer, f"bufferView {index}: buffer")
        start = _int(view.get("byteOffset", 0), self, f"bufferView {index}: byteOffset")
        length = _int(view.get("byteLength"), self, f"bufferView {index}: byteLength", minimum=1)
        if start + length > len(self.buffers[buffer]):
            raise self.error(f"bufferView {index}: bytes {start}..{start + length} lie outside "
                             f"buffer {buffer} ({len(self.buffers[buffer])} bytes)")
        return buffer, start, length

    def read_accessor(self, index):
        """(count, width) array of accessor ``index`` in its component type; normalized
        integers are not scaled. Sparse accessors are densified."""
        acc, dtype, width, buffer, start, stride = self.accessor_layout(index)
        count = acc["count"]
        if buffer is None:
            out = np.zeros((count, width), dtype=dtype)
        else:
            out = np.ndarray((count, width), dtype=dtype, buffer=self.buffers[buffer],
                             offset=start, strides=(stride, dtype.itemsize)).copy()
        if "sparse" in acc:
            self._apply_sparse(index, acc, out, dtype, width)
        return out

    def _apply_sparse(self, index, acc, out, dtype, width):
        sparse = acc["sparse"]
        where = f"accessor {index}: sparse"
        if not isinstance(sparse, dict):
            raise self.error(f"{where} is not an object")
        n = _int(sparse.get("count"), self, f"{where} count", minimum=1)
        if n > len(out):
            raise self.error(f"{where} count {n} exceeds the accessor's count {len(out)}")
        idx, val = sparse.get("indices"), sparse.get("values")
        if not isinstance(idx, dict) or not isinstance(val, dict):
            raise self.error(f"{where} needs 'indices' and 'values' objects")
        itype = COMPONENT_TYPES.get(idx.get("componentType"))
        if itype is None or itype.kind != "u":
            raise self.error(f"{where} indices: componentType {idx.get('componentType')!r} is "
                             "not an unsigned integer type")
        indices = self._packed(idx, itype, 1, n, f"{where} indices")[:, 0].astype(np.int64)
        values = self._packed(val, dtype, width, n, f"{where} values")
        if indices.size and (indices.max() >= len(out) or np.any(np.diff(indices) <= 0)):
            raise self.error(f"{where} indices are not strictly increasing below {len(out)}")
        out[indices] = values

    def _packed(self, spec, dtype, width, count, where):
        """(count, width) tightly packed values of a sparse indices/values object."""
        buffer, start, length = self.view_span(spec.get("bufferView"))
        offset = _int(spec.get("byteOffset", 0), self, f"{where} byteOffset")
        nbytes = count * width * dtype.itemsize
        if offset + nbytes > length:
            raise self.error(f"{where}: {nbytes} bytes from byte {offset} overrun their "
                             f"bufferView ({length} bytes)")
        return np.frombuffer(self.buffers[buffer], dtype=dtype, count=count * width,
                             offset=start + offset).reshape(count, width).copy()


def _int(value, doc, what, minimum=0):
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise doc.error(f"{what} must be an integer >= {minimum}, got {value!r}")
    if value > MAX_FILE_BYTES * 4:
        raise doc.error(f"{what} {value} is beyond any file this reader accepts")
    return value


# --------------------------------------------------------------------------- reading
def _reject_constant(name):
    raise ValueError(f"{name} is not valid JSON")


def _parse_json(data, path):
    if len(data) > MAX_JSON_BYTES:
        raise AssetError(f"{path}: the glTF JSON is {len(data) / 2**20:.1f} MiB; at most "
                         f"{MAX_JSON_BYTES >> 20} MiB are accepted")
    try:
        raw = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise AssetError(f"{path}: not valid glTF JSON: {first_line(exc)}") from None
    if not isinstance(raw, dict):
        raise AssetError(f"{path}: the glTF JSON is not an object")
    asset = raw.get("asset")
    version = asset.get("version") if isinstance(asset, dict) else None
    if not isinstance(version, str) or not version.startswith("2."):
        raise AssetError(f"{path}: not a glTF 2.0 file (asset.version is {version!r})")
    return raw


def _glb_chunks(data, path):
    """The JSON chunk of a GLB, once its header and chunk layout are checked."""
    if len(data) < 20:
        raise AssetError(f"{path}: not a GLB file ({len(data)} bytes, too short)")
    magic, version, length = data[:4], *struct.unpack_from("<II", data, 4)
    if magic != GLB_MAGIC:
        raise AssetError(f"{path}: not a GLB file (no 'glTF' magic)")
    if version != 2:
        raise AssetError(f"{path}: GLB container version {version} (only 2 is supported)")
    if length != len(data):
        raise AssetError(f"{path}: the GLB header declares {length} bytes, the file has "
                         f"{len(data)}")
    chunks, at = [], 12
    while at < length:
        if at + 8 > length:
            raise AssetError(f"{path}: truncated GLB chunk header at byte {at}")
        size, kind = struct.unpack_from("<II", data, at)
        if at + 8 + size > length:
            raise AssetError(f"{path}: GLB chunk at byte {at} declares {size} bytes beyond the "
                             "end of the file")
        chunks.append((kind, at + 8, size))
        at += 8 + size
    if not chunks or chunks[0][0] != GLB_JSON:
        raise AssetError(f"{path}: the first GLB chunk is not JSON")
    binary = [c for c in chunks[1:] if c[0] == GLB_BIN]
    if len(binary) > 1 or (binary and chunks[1][0] != GLB_BIN):
        raise AssetError(f"{path}: a GLB holds at most one BIN chunk, right after the JSON")
    _, start, size = chunks[0]
    return data[start:start + size]


def check_relative_uri(uri, folder, path, what):
    """The file a relative URI names inside ``folder``; AssetError for absolute URIs,
    other schemes, and paths that leave the folder (also through symlinks)."""
    if not isinstance(uri, str) or not uri:
        raise AssetError(f"{path}: {what} has an empty or non-string uri")
    name = unquote(uri)
    if ("\x00" in name or name.startswith(("/", "\\")) or "://" in uri
            or (len(name) > 1 and name[1] == ":") or ":" in name.split("/")[0]):
        raise AssetError(f"{path}: {what} uri {uri[:80]!r} is absolute or not a file path "
                         "(only paths relative to the file's folder are read)")
    target = Path(os.path.normpath(folder / name))
    real_folder = Path(os.path.realpath(folder))
    real = Path(os.path.realpath(target))
    if ".." in Path(name).parts or (real != real_folder and real_folder not in real.parents):
        raise AssetError(f"{path}: {what} uri {uri[:80]!r} leaves the file's folder")
    return target


def decode_data_uri(uri, limit, path, what):
    """Bytes of a base64 ``data:`` URI of at most ``limit`` decoded bytes."""
    head, comma, payload = uri.partition(",")
    if not comma or not head.endswith(";base64"):
        raise AssetError(f"{path}: {what} data: URI is not base64 encoded")
    if len(payload) * 3 // 4 > limit + 3:
        raise AssetError(f"{path}: {what} data: URI holds more than its declared "
                         f"{limit} bytes")
    try:
        return base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise AssetError(f"{path}: {what} data: URI is not valid base64: "
                         f"{first_line(exc)}") from None


def load_document(path):
    """Read and check a .gltf/.glb file and the buffers it names (see module docstring)."""
    GLTF2 = require("glTF files need pygltflib: pip install pygltflib", "pygltflib").GLTF2

    path = Path(path)
    data = read_regular_file(path, MAX_FILE_BYTES, AssetError, "glTF file")
    glb = data[:4] == GLB_MAGIC or path.suffix.lower() == ".glb"
    # The GLB header and chunk lengths are checked first: pygltflib trusts them.
    text = _glb_chunks(data, path) if glb else data
    raw = _parse_json(text, path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gltf = (GLTF2.load_from_bytes(data) if glb
                    else GLTF2.from_json(bytes(text).decode("utf-8"), infer_missing=True))
    except Exception as exc:  # pygltflib/dataclasses-json raise anything on bad types
        raise AssetError(f"{path}: malformed glTF: {first_line(exc)}") from None
    blob = gltf.binary_blob() if glb else None
    doc = Document(path=path, folder=path.resolve().parent, gltf=gltf, raw=raw, glb=glb)
    for key in ("accessors", "bufferViews", "buffers", "meshes", "nodes", "scenes", "images",
                "skins"):
        doc.items(key)
    _refuse_compression(doc)
    for i, buf in enumerate(doc.items("buffers")):
        doc.buffers.append(_buffer_data(doc, i, buf, blob))
    for i, image in enumerate(doc.items("images")):
        if isinstance(image, dict) and "uri" in image and not str(image["uri"]).startswith("data:"):
            check_relative_uri(image["uri"], doc.folder, path, f"image {i}")
    return doc


def _refuse_compression(doc):
    used = set(doc.items("extensionsUsed")) | set(doc.items("extensionsRequired"))
    for name, kind in COMPRESSION.items():
        if name in used:
            raise doc.error(f"{kind} geometry ({name}) is not supported; decompress it first "
                            "(e.g. gltf-transform)")


def _buffer_data(doc, index, buf, blob):
    where = f"buffer {index}"
    if not isinstance(buf, dict):
        raise doc.error(f"{where} is not an object")
    declared = _int(buf.get("byteLength"), doc, f"{where}: byteLength", minimum=1)
    if declared > MAX_FILE_BYTES:
        raise doc.error(f"{where}: byteLength {declared} exceeds {MAX_FILE_BYTES >> 20} MiB")
    uri = buf.get("uri")
    if uri is None:
        if not doc.glb or index != 0 or blob is None:
            raise doc.error(f"{where} has no uri and is not the GLB's binary chunk")
        data = blob
    elif isinstance(uri, str) and uri.startswith("data:"):
        data = decode_data_uri(uri, declared, doc.path, where)
    else:
        target = check_relative_uri(uri, doc.folder, doc.path, where)
        data = read_regular_file(target, MAX_FILE_BYTES, AssetError, f"{where} file")
        doc.buffer_files[index] = target
    if len(data) < declared:
        raise doc.error(f"{where} declares {declared} bytes but holds {len(data)}")
    return bytes(data)


# --------------------------------------------------------------------------- writing
def glb_bytes(raw, blob):
    """A GLB container: the JSON ``raw`` (dict) and the binary chunk ``blob`` (or None)."""
    text = json.dumps(raw, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    parts = [struct.pack("<II", len(text), GLB_JSON), text]
    if blob is not None:
        blob = bytes(blob) + b"\0" * (-len(blob) % 4)
        parts += [struct.pack("<II", len(blob), GLB_BIN), blob]
    body = b"".join(parts)
    return GLB_MAGIC + struct.pack("<II", 2, 12 + len(body)) + body


def data_uri(data):
    return "data:application/octet-stream;base64," + base64.b64encode(bytes(data)).decode("ascii")
