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
