"""Accept only the weighting graphs this project exports, before onnxruntime sees them.

An ONNX graph is a program: a ``Loop`` can run for 2^63 trips, a ``ConstantOfShape`` or
an ``Expand`` can allocate what its input says, a ``Concat`` chain can double a width
thirty times. So a rig's model is decoded strictly (:func:`onnx_reader.read_model`) and
checked against what the exporters write - the plain MLP, the Fourier-feature variant,
the int8 dynamically quantised variant, at any depth and width within limits:

- only the ops below, in the default domain, with only the attributes listed and only
  plain numbers as attribute values (no subgraphs, no tensors);
- the inputs ``points`` float32 [N, 3] and ``temperature`` float32 [], the outputs
  ``weights`` (and ``logits``) float32 [N, k], every node in topological order, every
  name defined once;
- every tensor's shape inferred symbolically: a batch tensor is [N, w] with w <= MAX_WIDTH,
  everything else is an initializer or a scalar; matrix products multiply by constants
  only; the per-point widths and multiply-adds are summed and bounded
  (MAX_ACTIVATIONS_PER_POINT, MAX_MACS_PER_POINT), so memory per chunk and time per point
  are bounded by constants known before anything runs.

The check reads structure only: nothing is evaluated and no initializer is copied.
"""

from dataclasses import dataclass

from .onnx_reader import OnnxReadError, read_model
from .signature import INPUT_NAMES, INPUT_POINTS, INPUT_TEMPERATURE, OUTPUT_LOGITS, OUTPUT_WEIGHTS

N = "N"  # the symbolic batch dimension
FLOAT, UINT8, INT8, INT32 = 1, 2, 3, 6
TYPE_NAMES = {FLOAT: "float32", UINT8: "uint8", INT8: "int8", INT32: "int32"}
OPSET_RANGE = (13, 21)        # default-domain opsets onnxruntime >= 1.17 runs; we write 17
IR_RANGE = (7, 10)
MAX_NODES = 512
MAX_WIDTH = 16384             # features per point of any tensor
MAX_ACTIVATIONS_PER_POINT = 1 << 18  # summed over every node output (x chunk x 4 B = memory bound)
MAX_MACS_PER_POINT = 1 << 27  # summed over Gemm/MatMul/MatMulInteger (the default rig: ~1.1M)
ALLOWED_DOMAINS = ("", "ai.onnx", "com.microsoft")  # imports; nodes must use the default domain

# op -> (allowed attributes, min inputs, max inputs, outputs)
OPS = {
    "Sub": ((), 2, 2, 1), "Mul": ((), 2, 2, 1), "Add": ((), 2, 2, 1), "Div": ((), 2, 2, 1),
    "Relu": ((), 1, 1, 1), "Cos": ((), 1, 1, 1), "Sin": ((), 1, 1, 1),
    "Gemm": (("alpha", "beta", "transA", "transB"), 2, 3, 1),
    "MatMul": ((), 2, 2, 1),
    "Concat": (("axis",), 1, 64, 1),
    "Softmax": (("axis",), 1, 1, 1),
    "Cast": (("to",), 1, 1, 1),
    "DynamicQuantizeLinear": ((), 1, 1, 3),
    "MatMulInteger": ((), 2, 4, 1),
}


class GraphRejected(ValueError):
    """The model is not a graph this project exports (reason in the message)."""


@dataclass
class Value:
    dtype: int
    shape: tuple     # ints and N (first axis only)
    constant: bool   # an initializer (or a product of initializers only)

    @property
    def batch(self):
        return bool(self.shape) and self.shape[0] == N

    @property
    def per_point(self):
        """Elements per point (batch tensors) or in total (constants)."""
        size = 1
        for d in self.shape:
            size *= 1 if d == N else d
        return size


@dataclass
class GraphSummary:
    ops: dict                 # {op_type: count}
    macs_per_point: int
    activations_per_point: int
    outputs: tuple            # ("weights", "logits") or ("weights",)


def _fail(msg):
    raise GraphRejected(msg)


def _broadcast(a, b, op):
    ra, rb = len(a.shape), len(b.shape)
    if max(ra, rb) > 2:
        _fail(f"{op} on a tensor of rank > 2")
    sa = (1,) * (max(ra, rb) - ra) + a.shape
    sb = (1,) * (max(ra, rb) - rb) + b.shape
    out = []
    for x, y in zip(sa, sb, strict=True):
        if x == y or y == 1:
            out.append(x)
        elif x == 1:
            out.append(y)
        else:
            _fail(f"{op} of shapes {_fmt(a.shape)} and {_fmt(b.shape)} does not broadcast")
    shape = tuple(out)
    if N in shape[1:]:
        _fail(f"{op} puts the batch axis second")
    return shape


def _fmt(shape):
    return "[" + ", ".join(str(d) for d in shape) + "]"


def _matrix(v, op, what):
    if not (v.constant and len(v.shape) == 2):
        _fail(f"{op} {what} must be a 2-D initializer")
    return v.shape


def _infer(node, args):
    """Output Values of one allowed node from its input Values; GraphRejected otherwise."""
    op, at = node.op_type, node.attributes
    if op in ("Sub", "Mul", "Add", "Div"):
        a, b = args
        if a.dtype != FLOAT or b.dtype != FLOAT:
            _fail(f"{op} on {TYPE_NAMES[a.dtype]} and {TYPE_NAMES[b.dtype]}")
        return [Value(FLOAT, _broadcast(a, b, op), a.constant and b.constant)]
    if op in ("Relu", "Cos", "Sin", "Softmax"):
        (a,) = args
        if a.dtype != FLOAT:
            _fail(f"{op} on {TYPE_NAMES[a.dtype]}")
        if op == "Softmax" and (not a.batch or len(a.shape) != 2 or at.get("axis", -1) not in (1, -1)):
            _fail("Softmax must run along the second axis of an [N, k] tensor")
        return [Value(FLOAT, a.shape, a.constant)]
    if op == "Cast":
        if at.get("to") != FLOAT:
            _fail(f"Cast to data type {at.get('to')} (only float32 is exported)")
        return [Value(FLOAT, args[0].shape, args[0].constant)]
    if op == "Gemm":
        a, b = args[0], args[1]
        if at.get("transA", 0) != 0 or at.get("transB", 0) not in (0, 1):
            _fail("Gemm with transA or an unusual transB")
        if not (a.batch and len(a.shape) == 2 and a.dtype == FLOAT and b.dtype == FLOAT):
            _fail("Gemm needs a float32 [N, d] input")
        rows, cols = _matrix(b, op, "weight")
        d_in, d_out = (cols, rows) if at.get("transB", 0) == 1 else (rows, cols)
        if d_in != a.shape[1]:
            _fail(f"Gemm weight {_fmt(b.shape)} does not fit an input of width {a.shape[1]}")
        if len(args) == 3:
            c = args[2]
            if not (c.constant and c.dtype == FLOAT and c.shape in ((), (1,), (d_out,), (1, d_out))):
                _fail(f"Gemm bias {_fmt(c.shape)} is not a float32 initializer of width {d_out}")
        return [Value(FLOAT, (N, d_out), False)], d_in * d_out
    if op == "MatMul":
        a, b = args
        if not (a.batch and len(a.shape) == 2 and a.dtype == FLOAT and b.dtype == FLOAT):
            _fail("MatMul needs a float32 [N, d] input")
        rows, cols = _matrix(b, op, "weight")
        if rows != a.shape[1]:
            _fail(f"MatMul weight {_fmt(b.shape)} does not fit an input of width {a.shape[1]}")
        return [Value(FLOAT, (N, cols), False)], rows * cols
    if op == "Concat":
        if at.get("axis") not in (1, -1):
            _fail("Concat must join along the second axis")
        if not all(v.batch and len(v.shape) == 2 and v.dtype == args[0].dtype for v in args):
            _fail("Concat joins only [N, d] tensors of one type")
        return [Value(args[0].dtype, (N, sum(v.shape[1] for v in args)), False)]
    if op == "DynamicQuantizeLinear":
        (a,) = args
        if a.dtype != FLOAT or not a.batch:
            _fail("DynamicQuantizeLinear needs a float32 [N, d] input")
        return [Value(UINT8, a.shape, False), Value(FLOAT, (), False), Value(UINT8, (), False)]
    if op == "MatMulInteger":
        a, b = args[0], args[1]
        if not (a.batch and len(a.shape) == 2 and a.dtype in (UINT8, INT8)
                and b.dtype in (UINT8, INT8)):
            _fail("MatMulInteger needs an 8-bit [N, d] input and 8-bit weights")
        rows, cols = _matrix(b, op, "weight")
        if rows != a.shape[1]:
            _fail(f"MatMulInteger weight {_fmt(b.shape)} does not fit an input of width {a.shape[1]}")
        for zp, allowed in zip(args[2:], ({()}, {(), (1,), (cols,)}), strict=False):
            if zp.shape not in allowed or zp.dtype not in (UINT8, INT8, INT32) or zp.batch:
                _fail(f"MatMulInteger zero point of shape {_fmt(zp.shape)}")
        return [Value(INT32, (N, cols), False)], rows * cols
    raise AssertionError(op)  # pragma: no cover - OPS and _infer list the same ops


def _check_declared(info, expected, what):
    if info.elem_type != FLOAT:
        _fail(f"{what} {info.name!r} is not float32")
    if info.rank_known and len(info.dims) != len(expected):
        _fail(f"{what} {info.name!r} has rank {len(info.dims)}, expected {len(expected)}")
    for got, want in zip(info.dims, expected, strict=False):
        if want != N and isinstance(got, int) and got != want:
            _fail(f"{what} {info.name!r} is declared {_fmt(info.dims)}, expected {_fmt(expected)}")


def check_graph(model_bytes, k):
    """Raise :class:`GraphRejected` unless ``model_bytes`` is an exported weighting graph
    ``points[N, 3], temperature[] -> weights[N, k] (, logits[N, k])``.

    returns : GraphSummary
    """
    try:
        model = read_model(model_bytes)
    except OnnxReadError as exc:
        raise GraphRejected(str(exc)) from None
    if model.ir_version is None or not IR_RANGE[0] <= model.ir_version <= IR_RANGE[1]:
        _fail(f"ONNX IR version {model.ir_version} (accepted: {IR_RANGE[0]}-{IR_RANGE[1]})")
    default = [v for d, v in model.opsets if d in ("", "ai.onnx")]
    if len(default) != 1 or not (isinstance(default[0], int)
                                 and OPSET_RANGE[0] <= default[0] <= OPSET_RANGE[1]):
        _fail(f"default-domain opset {default} (accepted: one of {OPSET_RANGE[0]}-{OPSET_RANGE[1]})")
    other = sorted({d for d, _ in model.opsets} - set(ALLOWED_DOMAINS))
    if other:
        _fail(f"imports operator domain {other[0]!r}")
    if len(model.nodes) > MAX_NODES:
        _fail(f"{len(model.nodes)} nodes (at most {MAX_NODES})")
    if tuple(i.name for i in model.inputs) != INPUT_NAMES:
        _fail(f"inputs are ({', '.join(i.name for i in model.inputs)}), expected "
              f"({', '.join(INPUT_NAMES)})")
    _check_declared(model.inputs[0], (N, 3), "input")
    _check_declared(model.inputs[1], (), "input")
    values = {name: Value(t.data_type, t.dims, True) for name, t in model.initializers.items()}
    for name in INPUT_NAMES:
        if name in values:
            _fail(f"an initializer shadows the input {name!r}")
    values[INPUT_POINTS] = Value(FLOAT, (N, 3), False)
    values[INPUT_TEMPERATURE] = Value(FLOAT, (), False)
    ops, macs, acts = {}, 0, 0
    for node in model.nodes:
        op = node.op_type
        spec = OPS.get(op)
        if spec is None:
            _fail(f"operator {op or '(none)'!r} is not one this project exports")
        if node.domain not in ("", "ai.onnx"):
            _fail(f"{op} node in operator domain {node.domain!r}")
        names, lo, hi, n_out = spec
        extra = sorted(set(node.attributes) - set(names))
        if extra:
            _fail(f"{op} node has attribute {extra[0]!r}")
        if not lo <= len(node.inputs) <= hi or len(node.outputs) != n_out:
            _fail(f"{op} node with {len(node.inputs)} inputs and {len(node.outputs)} outputs")
        args = []
        for name in node.inputs:
            if name not in values:
                _fail(f"{op} node reads {name!r} before anything defines it")
            args.append(values[name])
        result = _infer(node, args)
        outs, cost = (result if isinstance(result, tuple) else (result, 0))
        for name, value in zip(node.outputs, outs, strict=True):
            if not name or name in values:
                _fail(f"{op} node output {name!r} is empty or defined twice")
            if value.per_point > MAX_WIDTH:
                _fail(f"{op} node output {name!r} has {value.per_point} features per point "
                      f"(at most {MAX_WIDTH})")
            values[name] = value
            acts += value.per_point
        macs += cost
        ops[op] = ops.get(op, 0) + 1
    if acts > MAX_ACTIVATIONS_PER_POINT:
        _fail(f"{acts} intermediate values per point (at most {MAX_ACTIVATIONS_PER_POINT})")
    if macs > MAX_MACS_PER_POINT:
        _fail(f"{macs} multiply-adds per point (at most {MAX_MACS_PER_POINT})")
    names = tuple(o.name for o in model.outputs)
    if names not in ((OUTPUT_WEIGHTS,), (OUTPUT_WEIGHTS, OUTPUT_LOGITS),
                     (OUTPUT_LOGITS, OUTPUT_WEIGHTS)):
        _fail(f"outputs are ({', '.join(names)}), expected ({OUTPUT_WEIGHTS}, {OUTPUT_LOGITS})")
    for info in model.outputs:
        value = values.get(info.name)
        if value is None:
            _fail(f"output {info.name!r} is not computed by any node")
        if value.dtype != FLOAT or value.shape != (N, k):
            _fail(f"output {info.name!r} is {TYPE_NAMES[value.dtype]} {_fmt(value.shape)}, "
                  f"expected float32 [N, {k}] (one column per control point)")
        _check_declared(info, (N, k), "output")
    return GraphSummary(ops, macs, acts, names)
