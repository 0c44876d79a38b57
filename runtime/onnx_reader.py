"""Read the nodes and float32 initializers of an ONNX model without the onnx package.

The runtime must not need ``onnx`` (it ships with the training extra), yet the
piecewise-linear weight engine needs the network's parameters, and onnxruntime does
not expose them. An ONNX file is a protobuf ``ModelProto``; this module decodes the
few fields it needs straight from the wire format:

    ModelProto.graph (7) -> GraphProto.node (1), .initializer (5)
    NodeProto: input (1), output (2), op_type (4), attribute (5), domain (7)
    AttributeProto: name (1), f (2), i (3)
    TensorProto: dims (1), data_type (2), float_data (4), name (8), raw_data (9),
                 data_location (14)

Anything it cannot decode raises :class:`OnnxReadError`; callers then fall back to
onnxruntime, which stays the reference evaluator for every model.
"""

import struct
from dataclasses import dataclass, field

import numpy as np

FLOAT = 1  # TensorProto.DataType.FLOAT


class OnnxReadError(ValueError):
    """The bytes are not a model this reader can decode."""


@dataclass
class Node:
    op_type: str
    inputs: list
    outputs: list
    attributes: dict = field(default_factory=dict)
    domain: str = ""


def _varint(buf, pos):
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise OnnxReadError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise OnnxReadError("varint too long")


def _fields(buf):
    """Yield (field number, wire type, value) for one message; value is an int or bytes."""
    pos, end = 0, len(buf)
    while pos < end:
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise OnnxReadError(f"unsupported protobuf wire type {wire}")
        if pos > end:
            raise OnnxReadError("truncated message")
        yield number, wire, value


def _packed_varints(value, wire):
    if wire == 0:
        return [value]
    out, pos = [], 0
    while pos < len(value):
        v, pos = _varint(value, pos)
        out.append(v)
    return out


def _attribute(buf):
    name, val = "", None
    for number, wire, value in _fields(buf):
        if number == 1:
            name = bytes(value).decode("utf-8")
        elif number == 2 and wire == 5:
            val = struct.unpack("<f", value)[0]
        elif number == 3 and wire == 0:
            val = value - (1 << 64) if value >= 1 << 63 else value
    return name, val


def _node(buf):
    node = Node("", [], [])
    for number, _, value in _fields(buf):
        if number == 1:
            node.inputs.append(bytes(value).decode("utf-8"))
        elif number == 2:
            node.outputs.append(bytes(value).decode("utf-8"))
        elif number == 4:
            node.op_type = bytes(value).decode("utf-8")
        elif number == 5:
            key, val = _attribute(value)
            node.attributes[key] = val
        elif number == 7:
            node.domain = bytes(value).decode("utf-8")
    return node


def _tensor(buf):
    dims, dtype, name, raw, floats, external = [], None, "", None, [], False
    for number, wire, value in _fields(buf):
        if number == 1:
            dims += _packed_varints(value, wire)
        elif number == 2:
            dtype = value
        elif number == 4:
            floats.append(np.frombuffer(bytes(value), dtype="<f4") if wire == 2
                          else np.frombuffer(bytes(value), dtype="<f4", count=1))
        elif number == 8:
            name = bytes(value).decode("utf-8")
        elif number == 9:
            raw = bytes(value)
        elif number == 14:
            external = value == 1
    if external:
        raise OnnxReadError(f"initializer {name!r} is stored outside the model")
    if dtype != FLOAT:
        return name, None  # not a float32 tensor: reported as absent
    count = int(np.prod(dims)) if dims else 1
    data = np.frombuffer(raw, dtype="<f4") if raw is not None else (
        np.concatenate(floats) if floats else np.zeros(0, "<f4"))
    if data.size != count:
        raise OnnxReadError(f"initializer {name!r} holds {data.size} values for shape {dims}")
    return name, data.astype(np.float32).reshape(dims)


def read_graph(model_bytes):
    """Decode an ONNX model -> (nodes: list[Node], initializers: {name: float32 array}).

    Non-float initializers are left out. Raises OnnxReadError on malformed input.
    """
    buf = memoryview(model_bytes)
    graph = None
    for number, wire, value in _fields(buf):
        if number == 7 and wire == 2:
            graph = value
    if graph is None:
        raise OnnxReadError("no graph in the model")
    nodes, inits = [], {}
    for number, wire, value in _fields(graph):
        if wire != 2:
            continue
        if number == 1:
            nodes.append(_node(value))
        elif number == 5:
            name, arr = _tensor(value)
            if arr is not None:
                inits[name] = arr
    return nodes, inits


# --------------------------------------------------------------------------- strict model view
# The fields a model this project writes may hold; anything else (functions, training
# info, sparse or external tensors, subgraph or tensor attributes, a repeated singular
# field that protobuf would silently merge) is refused by read_model.
ITEMSIZE = {1: 4, 2: 1, 3: 1, 6: 4}  # FLOAT, UINT8, INT8, INT32
# the portable graphs' constants add INT64 (a Reshape's shape), BOOL and DOUBLE (MLS)
PORTABLE_ITEMSIZE = {**ITEMSIZE, 7: 8, 9: 1, 11: 8}
MODEL_FIELDS = {1: "ir_version", 2: "producer_name", 3: "producer_version", 4: "domain",
                5: "model_version", 6: "doc_string", 7: "graph", 8: "opset_import",
                14: "metadata_props"}
GRAPH_FIELDS = {1: "node", 2: "name", 5: "initializer", 10: "doc_string", 11: "input",
                12: "output", 13: "value_info"}
NODE_FIELDS = {1: "input", 2: "output", 3: "name", 4: "op_type", 5: "attribute",
               6: "doc_string", 7: "domain"}
ATTRIBUTE_FIELDS = {1: "name", 2: "f", 3: "i", 13: "doc_string", 20: "type"}
TENSOR_FIELDS = {1: "dims", 2: "data_type", 4: "float_data", 5: "int32_data", 8: "name",
                 9: "raw_data", 12: "doc_string", 13: "external_data", 14: "data_location"}
ATTRIBUTE_KINDS = {4: "a string", 5: "a tensor", 6: "a subgraph", 7: "a list", 8: "a list",
                   9: "a list", 10: "tensors", 11: "subgraphs", 14: "a type", 15: "types",
                   21: "a sparse tensor", 22: "sparse tensors", 23: "a type"}
REPEATED = {"node", "initializer", "input", "output", "value_info", "opset_import",
            "metadata_props", "attribute", "dims", "float_data", "int32_data"}


@dataclass
class TensorInfo:
    name: str
    data_type: int
    dims: tuple


@dataclass
class ValueInfo:
    name: str
    elem_type: int
    dims: tuple  # ints, dimension names (str) or None (unknown)
    rank_known: bool = True


@dataclass
class Model:
    ir_version: int
    opsets: list            # [(domain, version)]
    nodes: list             # [Node]; attributes are {name: int | float}
    initializers: dict      # {name: TensorInfo}
    inputs: list            # [ValueInfo]
    outputs: list           # [ValueInfo]


def _strict_fields(buf, allowed, what):
    """(field name, wire, value) for a message whose field numbers must be in ``allowed``."""
    seen = set()
    for number, wire, value in _fields(buf):
        name = allowed.get(number)
        if name is None:
            raise OnnxReadError(f"{what} has field {number}, which this project never writes")
        if name not in REPEATED:
            if name in seen:
                raise OnnxReadError(f"{what} repeats its field '{name}'")
            seen.add(name)
        yield name, wire, value


def _text(value):
    try:
        return bytes(value).decode("utf-8")
    except (TypeError, UnicodeDecodeError):
        raise OnnxReadError("a name is not UTF-8 text") from None


def _strict_attribute(buf):
    name, val, kind = "", None, None
    for number, _, _ in _fields(buf):  # name (field 1) comes first in a serialised attribute
        if number in ATTRIBUTE_KINDS:
            for n, _, v in _fields(buf):
                name = _text(v) if n == 1 else name
            raise OnnxReadError(f"attribute {name!r} holds {ATTRIBUTE_KINDS[number]} "
                                "(only plain numbers are exported)")
    for field_name, wire, value in _strict_fields(buf, ATTRIBUTE_FIELDS, "an attribute"):
        if field_name == "name":
            name = _text(value)
        elif field_name == "f" and wire == 5:
            val = struct.unpack("<f", value)[0]
        elif field_name == "i" and wire == 0:
            val = value - (1 << 64) if value >= 1 << 63 else value
        elif field_name == "type" and wire == 0:
            kind = value
    if kind not in (1, 2) or val is None:  # FLOAT or INT, with its value
        raise OnnxReadError(f"attribute {name!r} is not a plain number")
    return name, val


def _strict_node(buf):
    node = Node("", [], [])
    for field_name, _, value in _strict_fields(buf, NODE_FIELDS, "a node"):
        if field_name == "input":
            node.inputs.append(_text(value))
        elif field_name == "output":
            node.outputs.append(_text(value))
        elif field_name == "op_type":
            node.op_type = _text(value)
        elif field_name == "domain":
            node.domain = _text(value)
        elif field_name == "attribute":
            key, val = _strict_attribute(value)
            if key in node.attributes:
                raise OnnxReadError(f"a {node.op_type or 'node'} node repeats attribute {key!r}")
            node.attributes[key] = val
    return node


def _strict_tensor(buf, itemsize=ITEMSIZE):
    dims, dtype, name, size, values, floats = [], None, "", None, 0, []
    for field_name, wire, value in _strict_fields(buf, TENSOR_FIELDS, "an initializer"):
        if field_name == "dims":
            dims += _packed_varints(value, wire)
        elif field_name == "data_type":
            dtype = value
        elif field_name == "name":
            name = _text(value)
        elif field_name == "raw_data":
            size = len(value)
            floats.append(value)
        elif field_name == "float_data":
            values += len(value) // 4 if wire == 2 else 1
            floats.append(value)
        elif field_name == "int32_data":
            values += len(_packed_varints(value, wire))
        elif field_name == "external_data" or (field_name == "data_location" and value != 0):
            raise OnnxReadError(f"initializer {name!r} is stored outside the model")
    if dtype not in itemsize:
        raise OnnxReadError(f"initializer {name!r} has data type {dtype}, which this project "
                            "never writes")
    if len(dims) > 2 or any(d >= 1 << 40 for d in dims):
        raise OnnxReadError(f"initializer {name!r} has shape {dims}")
    count = int(np.prod(dims, dtype=np.int64)) if dims else 1
    held = size // itemsize[dtype] if size is not None else values
    if (size is not None and (values or size % itemsize[dtype])) or held != count:
        raise OnnxReadError(f"initializer {name!r} holds {held} values for shape {dims}")
    if dtype == FLOAT and not all(np.isfinite(np.frombuffer(v, dtype="<f4")).all()
                                  for v in floats if len(v) % 4 == 0):
        raise OnnxReadError(f"initializer {name!r} holds NaN or infinite values")
    if dtype == 11 and not all(np.isfinite(np.frombuffer(v, dtype="<f8")).all()
                               for v in floats if len(v) % 8 == 0):
        raise OnnxReadError(f"initializer {name!r} holds NaN or infinite values")
    return TensorInfo(name, dtype, tuple(dims))


def _value_info(buf):
    """ValueInfoProto -> ValueInfo (a tensor type; anything else is refused)."""
    name, elem, dims, rank_known = "", None, [], False
    for number, wire, value in _fields(buf):
        if number == 1 and wire == 2:
            name = _text(value)
        elif number == 2 and wire == 2:  # TypeProto
            for tn, tw, tv in _fields(value):
                if tn != 1 or tw != 2:  # only tensor_type
                    raise OnnxReadError("a graph input or output is not a tensor")
                for fn, fw, fv in _fields(tv):
                    if fn == 1 and fw == 0:
                        elem = fv
                    elif fn == 2 and fw == 2:
                        rank_known = True
                        for dn, dw, dv in _fields(fv):
                            if dn == 1 and dw == 2:
                                dims.append(_dimension(dv))
    return ValueInfo(name, elem, tuple(dims), rank_known)


def _dimension(buf):
    dim = None
    for number, wire, value in _fields(buf):
        if number == 1 and wire == 0:
            dim = value
        elif number == 2 and wire == 2:
            dim = _text(value)
    return dim


def _opset(buf):
    domain, version = "", None
    for number, wire, value in _fields(buf):
        if number == 1 and wire == 2:
            domain = _text(value)
        elif number == 2 and wire == 0:
            version = value
    return domain, version


def read_model(model_bytes, itemsize=ITEMSIZE):
    """Decode an ONNX model strictly -> :class:`Model` (nothing is evaluated or allocated
    beyond the structure itself). Raises OnnxReadError for anything outside the fields
    this project writes. itemsize : {initializer data type: bytes} accepted (the
    weighting graphs' ITEMSIZE by default; PORTABLE_ITEMSIZE for the portable graphs)."""
    buf = memoryview(model_bytes)
    ir_version, opsets, graph = None, [], None
    for field_name, wire, value in _strict_fields(buf, MODEL_FIELDS, "the model"):
        if field_name == "ir_version" and wire == 0:
            ir_version = value
        elif field_name == "opset_import" and wire == 2:
            opsets.append(_opset(value))
        elif field_name == "graph" and wire == 2:
            graph = value
    if graph is None:
        raise OnnxReadError("no graph in the model")
    model = Model(ir_version, opsets, [], {}, [], [])
    for field_name, wire, value in _strict_fields(graph, GRAPH_FIELDS, "the graph"):
        if wire != 2:
            continue
        if field_name == "node":
            model.nodes.append(_strict_node(value))
        elif field_name == "initializer":
            tensor = _strict_tensor(value, itemsize)
            if tensor.name in model.initializers:
                raise OnnxReadError(f"initializer {tensor.name!r} is defined twice")
            model.initializers[tensor.name] = tensor
        elif field_name == "input":
            model.inputs.append(_value_info(value))
        elif field_name == "output":
            model.outputs.append(_value_info(value))
    return model
