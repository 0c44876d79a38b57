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

Two profiles share these rules (:class:`Profile`):

- ``WEIGHTS`` (:func:`check_graph`, a rig's ``model.onnx`` and an export's
  ``weights.onnx``): the ops above plus only the lock's (LOCK_OPS: ``Split`` of the points
  into columns, ``Exp``, ``Log``, ``Min``, ``Max``, comparisons, ``Or``, ``Where``, a
  2-D ``Transpose``). Tensors that depend on the temperature alone (the blend lock's
  k×k anchor matrix) may hold up to k² values and count once, not per point; a matrix
  product still multiplies by an initializer, never batch by batch.
- ``PORTABLE`` (:func:`check_portable_graph`, an export's ``mls_*`` and ``deform_*``
  graphs): the weights profile's ops plus the per-point algebra of MLS (PORTABLE_OPS),
  float64 and int64/bool constants, products of a batch tensor with a matrix that
  depends on the targets only (never batch by batch), every tensor of rank <= 2 except
  the one ``Reshape`` to the output ``linear`` [N, 3, 3], and at most
  MAX_PORTABLE_NODES nodes; the inputs ``points`` [N, 3] (, ``logits`` [N, k]),
  ``targets`` [k, 3], ``temperature`` [], the outputs ``deformed`` [N, 3] and ``linear``
  [N, 3, 3], all float32.

The check reads structure only: nothing is evaluated and no initializer is copied.
"""

from dataclasses import dataclass

from .onnx_reader import PORTABLE_ITEMSIZE, OnnxReadError, read_model
from .signature import INPUT_POINTS, INPUT_TEMPERATURE, OUTPUT_LOGITS, OUTPUT_WEIGHTS

N = "N"  # the symbolic batch dimension
FLOAT, UINT8, INT8, INT32, INT64, BOOL, DOUBLE = 1, 2, 3, 6, 7, 9, 11
TYPE_NAMES = {FLOAT: "float32", UINT8: "uint8", INT8: "int8", INT32: "int32", INT64: "int64",
              BOOL: "bool", DOUBLE: "float64"}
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
# the locks' ops (runtime/lock.py as a graph: exporters/portable_graph.py)
LOCK_OPS = {
    "Split": (("axis",), 1, 1, None), "Exp": ((), 1, 1, 1), "Log": ((), 1, 1, 1),
    "Min": ((), 2, 2, 1), "Max": ((), 2, 2, 1), "LessOrEqual": ((), 2, 2, 1),
    "Equal": ((), 2, 2, 1), "Or": ((), 2, 2, 1), "Where": ((), 3, 3, 1),
    "Transpose": ((), 1, 1, 1),
}
# MLS as a graph (per-point 3×3 and 4×4 algebra on [N, 1] columns)
PORTABLE_OPS = {
    "Neg": ((), 1, 1, 1), "Abs": ((), 1, 1, 1), "Sqrt": ((), 1, 1, 1), "Acos": ((), 1, 1, 1),
    "Less": ((), 2, 2, 1), "Greater": ((), 2, 2, 1), "GreaterOrEqual": ((), 2, 2, 1),
    "And": ((), 2, 2, 1), "ArgMax": (("axis", "keepdims", "select_last_index"), 1, 1, 1),
    "ReduceMax": (("keepdims",), 1, 1, 1), "Reshape": ((), 2, 2, 1),
}
MAX_SPLIT = 16  # outputs of one Split
MAX_FIXED_MACS = 1 << 24  # a product without the batch axis (the lock's k×k by k×1: k² <= 2^20)
MAX_PORTABLE_NODES = 1536  # the rigid composed graph has ~950, similarity ~1020


@dataclass(frozen=True)
class Profile:
    """What one family of graphs may hold (see the module docstring)."""

    name: str
    ops: dict
    floats: tuple      # element types arithmetic may run on
    max_nodes: int
    portable: bool     # targets-only matrices, rank-3 Reshape, int64 / float64 constants


WEIGHTS = Profile("weights", {**OPS, **LOCK_OPS}, (FLOAT,), MAX_NODES, False)
PORTABLE = Profile("portable", {**OPS, **LOCK_OPS, **PORTABLE_OPS}, (FLOAT, DOUBLE),
                   MAX_PORTABLE_NODES, True)
COMPARISONS = ("Less", "Greater", "LessOrEqual", "GreaterOrEqual", "Equal")


class GraphRejected(ValueError):
    """The model is not a graph this project exports (reason in the message)."""


@dataclass
class Value:
    dtype: int
    shape: tuple     # ints and N (first axis only)
    constant: bool   # an initializer (or a product of initializers only)
    fixed: bool = False  # depends on the temperature or the targets alone (no batch axis)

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


def _same_float(args, op, profile):
    types = {a.dtype for a in args}
    if len(types) != 1 or not types <= set(profile.floats):
        _fail(f"{op} on {' and '.join(TYPE_NAMES.get(a.dtype, str(a.dtype)) for a in args)}")
    return types.pop()


def _derived(args):
    """constant / fixed flags of an elementwise result."""
    constant = all(a.constant for a in args)
    return constant, not constant and not any(a.batch for a in args)


def _infer(node, args, profile):
    """Output Values of one allowed node from its input Values; GraphRejected otherwise."""
    for infer in (_infer_elementwise, _infer_layout, _infer_products):
        out = infer(node, args, profile)
        if out is not None:
            return out
    raise AssertionError(node.op_type)  # pragma: no cover - the profiles and _infer list the same ops


def _infer_elementwise(node, args, profile):
    """Arithmetic, comparisons, logic, Where, unary functions and Cast (None: another op)."""
    op, at = node.op_type, node.attributes
    if op in ("Sub", "Mul", "Add", "Div", "Min", "Max"):
        a, b = args
        dtype = _same_float(args, op, profile)
        return [Value(dtype, _broadcast(a, b, op), *_derived(args))]
    if op in COMPARISONS:
        a, b = args
        if op == "Equal" and a.dtype == b.dtype == INT64 and profile.portable:
            pass
        else:
            _same_float(args, op, profile)
        return [Value(BOOL, _broadcast(a, b, op), *_derived(args))]
    if op in ("Or", "And"):
        a, b = args
        if a.dtype != BOOL or b.dtype != BOOL:
            _fail(f"{op} on {TYPE_NAMES.get(a.dtype)} and {TYPE_NAMES.get(b.dtype)}")
        return [Value(BOOL, _broadcast(a, b, op), *_derived(args))]
    if op == "Where":
        c, a, b = args
        if c.dtype != BOOL:
            _fail("Where needs a bool condition")
        dtype = _same_float([a, b], op, profile)
        shape = _broadcast(Value(FLOAT, _broadcast(c, a, op), False), b, op)
        return [Value(dtype, shape, *_derived(args))]
    if op in ("Relu", "Cos", "Sin", "Softmax", "Exp", "Log", "Neg", "Abs", "Sqrt", "Acos"):
        (a,) = args
        dtype = _same_float(args, op, profile)
        if op == "Softmax" and (not a.batch or len(a.shape) != 2 or at.get("axis", -1) not in (1, -1)):
            _fail("Softmax must run along the second axis of an [N, k] tensor")
        return [Value(dtype, a.shape, a.constant, a.fixed)]
    if op == "Cast":
        allowed = (FLOAT, DOUBLE) if profile.portable else (FLOAT,)
        if at.get("to") not in allowed:
            _fail(f"Cast to data type {at.get('to')} (only "
                  f"{' or '.join(TYPE_NAMES[t] for t in allowed)} is exported)")
        return [Value(at["to"], args[0].shape, args[0].constant, args[0].fixed)]
    return None


def _infer_layout(node, args, profile):
    """Transpose, Split, ArgMax, ReduceMax, Reshape and Concat (None: another op)."""
    op, at = node.op_type, node.attributes
    if op == "Transpose":
        (a,) = args
        if a.batch or len(a.shape) != 2:
            _fail("Transpose only of a 2-D tensor without the batch axis")
        return [Value(a.dtype, a.shape[::-1], a.constant, a.fixed)]
    if op == "Split":
        (a,) = args
        n = len(node.outputs)
        if not (a.batch and len(a.shape) == 2 and at.get("axis") in (1, -1)):
            _fail("Split must cut an [N, d] tensor along its second axis")
        if not 1 <= n <= MAX_SPLIT or a.shape[1] % n:
            _fail(f"Split of width {a.shape[1]} into {n} equal parts")
        return [Value(a.dtype, (N, a.shape[1] // n), False) for _ in range(n)]
    if op == "ArgMax":
        (a,) = args
        if not (a.batch and len(a.shape) == 2 and at.get("axis") in (1, -1)
                and at.get("keepdims", 1) == 1):
            _fail("ArgMax only along the second axis of an [N, k] tensor, keeping it")
        return [Value(INT64, (N, 1), False)]
    if op == "ReduceMax":
        (a,) = args
        if a.batch or at.get("keepdims", 1) != 1 or len(a.shape) != 2:
            _fail("ReduceMax only of a 2-D tensor without the batch axis, to [1, 1]")
        _same_float(args, op, profile)
        return [Value(a.dtype, (1, 1), a.constant, not a.constant)]
    if op == "Reshape":
        a, shape = args
        if not (a.batch and len(a.shape) == 2 and a.shape[1] == 9 and shape.constant
                and shape.dtype == INT64 and shape.shape == (3,)):
            _fail("Reshape only of [N, 9] to [N, 3, 3] (a constant int64 shape)")
        return [Value(a.dtype, (N, 3, 3), False)]
    if op == "Concat":
        if at.get("axis") not in (1, -1):
            _fail("Concat must join along the second axis")
        if not all(v.batch and len(v.shape) == 2 and v.dtype == args[0].dtype for v in args):
            _fail("Concat joins only [N, d] tensors of one type")
        return [Value(args[0].dtype, (N, sum(v.shape[1] for v in args)), False)]
    return None


def _infer_products(node, args, profile):
    """Gemm, MatMul and the 8-bit products (None: another op)."""
    op, at = node.op_type, node.attributes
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
        if len(a.shape) != 2 or len(b.shape) != 2 or a.dtype != b.dtype \
                or a.dtype not in profile.floats:
            _fail(f"MatMul needs a {' or '.join(TYPE_NAMES[t] for t in profile.floats)} "
                  "[N, d] input")
        if b.batch or not (b.constant or (profile.portable and b.fixed)):
            _fail("MatMul weight must be a 2-D initializer")
        if not (a.batch or a.fixed or (profile.portable and a.constant)):
            _fail("MatMul needs a float32 [N, d] input")
        rows, cols = b.shape
        if rows != a.shape[1]:
            _fail(f"MatMul weight {_fmt(b.shape)} does not fit an input of width {a.shape[1]}")
        if a.batch:
            return [Value(a.dtype, (N, cols), False)], rows * cols
        if a.shape[0] * rows * cols > MAX_FIXED_MACS:
            _fail(f"MatMul of {_fmt(a.shape)} by {_fmt(b.shape)} without the batch axis "
                  f"(at most {MAX_FIXED_MACS} multiply-adds)")
        return [Value(a.dtype, (a.shape[0], cols), a.constant and b.constant,
                      not (a.constant and b.constant))], 0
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
    return None


def _check_declared(info, expected, what):
    if info.elem_type != FLOAT:
        _fail(f"{what} {info.name!r} is not float32")
    if info.rank_known and len(info.dims) != len(expected):
        _fail(f"{what} {info.name!r} has rank {len(info.dims)}, expected {len(expected)}")
    for got, want in zip(info.dims, expected, strict=False):
        if want != N and isinstance(got, int) and got != want:
            _fail(f"{what} {info.name!r} is declared {_fmt(info.dims)}, expected {_fmt(expected)}")


def _walk(model, k, profile, inputs):
    """Infer every node's outputs (GraphRejected on the first problem) -> (values, ops,
    macs, activations)."""
    if model.ir_version is None or not IR_RANGE[0] <= model.ir_version <= IR_RANGE[1]:
        _fail(f"ONNX IR version {model.ir_version} (accepted: {IR_RANGE[0]}-{IR_RANGE[1]})")
    default = [v for d, v in model.opsets if d in ("", "ai.onnx")]
    if len(default) != 1 or not (isinstance(default[0], int)
                                 and OPSET_RANGE[0] <= default[0] <= OPSET_RANGE[1]):
        _fail(f"default-domain opset {default} (accepted: one of {OPSET_RANGE[0]}-{OPSET_RANGE[1]})")
    other = sorted({d for d, _ in model.opsets} - set(ALLOWED_DOMAINS))
    if other:
        _fail(f"imports operator domain {other[0]!r}")
    if len(model.nodes) > profile.max_nodes:
        _fail(f"{len(model.nodes)} nodes (at most {profile.max_nodes})")
    names = tuple(name for name, _, _ in inputs)
    if tuple(i.name for i in model.inputs) != names:
        _fail(f"inputs are ({', '.join(i.name for i in model.inputs)}), expected "
              f"({', '.join(names)})")
    for info, (_name, shape, _) in zip(model.inputs, inputs, strict=True):
        _check_declared(info, shape, "input")
    values = {name: Value(t.data_type, t.dims, True) for name, t in model.initializers.items()}
    for name, shape, fixed in inputs:
        if name in values:
            _fail(f"an initializer shadows the input {name!r}")
        values[name] = Value(FLOAT, shape, False, fixed)
    ops, macs, acts = {}, 0, 0
    fixed_limit = max(MAX_WIDTH, k * k)  # the blend lock's k×k anchor matrix
    for node in model.nodes:
        op = node.op_type
        spec = profile.ops.get(op)
        if spec is None:
            _fail(f"operator {op or '(none)'!r} is not one this project exports")
        if node.domain not in ("", "ai.onnx"):
            _fail(f"{op} node in operator domain {node.domain!r}")
        allowed, lo, hi, n_out = spec
        extra = sorted(set(node.attributes) - set(allowed))
        if extra:
            _fail(f"{op} node has attribute {extra[0]!r}")
        if not lo <= len(node.inputs) <= hi or (n_out is not None and len(node.outputs) != n_out):
            _fail(f"{op} node with {len(node.inputs)} inputs and {len(node.outputs)} outputs")
        args = []
        for name in node.inputs:
            if name not in values:
                _fail(f"{op} node reads {name!r} before anything defines it")
            args.append(values[name])
        result = _infer(node, args, profile)
        outs, cost = (result if isinstance(result, tuple) else (result, 0))
        for name, value in zip(node.outputs, outs, strict=True):
            if not name or name in values:
                _fail(f"{op} node output {name!r} is empty or defined twice")
            if value.fixed:  # no batch axis: held once, not per point
                if value.per_point > fixed_limit:
                    _fail(f"{op} node output {name!r} has {value.per_point} values "
                          f"(at most {fixed_limit})")
            else:
                if value.per_point > MAX_WIDTH:
                    _fail(f"{op} node output {name!r} has {value.per_point} features per "
                          f"point (at most {MAX_WIDTH})")
                acts += value.per_point
            values[name] = value
        macs += cost
        ops[op] = ops.get(op, 0) + 1
    if acts > MAX_ACTIVATIONS_PER_POINT:
        _fail(f"{acts} intermediate values per point (at most {MAX_ACTIVATIONS_PER_POINT})")
    if macs > MAX_MACS_PER_POINT:
        _fail(f"{macs} multiply-adds per point (at most {MAX_MACS_PER_POINT})")
    return values, ops, macs, acts


def _check_outputs(model, values, expected):
    for info, (_name, shape) in zip(model.outputs, expected, strict=True):
        value = values.get(info.name)
        if value is None:
            _fail(f"output {info.name!r} is not computed by any node")
        if value.dtype != FLOAT or value.shape != shape:
            _fail(f"output {info.name!r} is {TYPE_NAMES.get(value.dtype)} {_fmt(value.shape)}, "
                  f"expected float32 {_fmt(shape)}"
                  + (" (one column per control point)" if shape[-1] != 3 else ""))
        _check_declared(info, shape, "output")


def _read(model_bytes, itemsize=None):
    try:
        return read_model(model_bytes) if itemsize is None else read_model(model_bytes, itemsize)
    except OnnxReadError as exc:
        raise GraphRejected(str(exc)) from None


def check_graph(model_bytes, k):
    """Raise :class:`GraphRejected` unless ``model_bytes`` is an exported weighting graph
    ``points[N, 3], temperature[] -> weights[N, k] (, logits[N, k])`` (the WEIGHTS profile).

    returns : GraphSummary
    """
    model = _read(model_bytes)
    inputs = ((INPUT_POINTS, (N, 3), False), (INPUT_TEMPERATURE, (), True))
    values, ops, macs, acts = _walk(model, k, WEIGHTS, inputs)
    names = tuple(o.name for o in model.outputs)
    if names not in ((OUTPUT_WEIGHTS,), (OUTPUT_WEIGHTS, OUTPUT_LOGITS),
                     (OUTPUT_LOGITS, OUTPUT_WEIGHTS)):
        _fail(f"outputs are ({', '.join(names)}), expected ({OUTPUT_WEIGHTS}, {OUTPUT_LOGITS})")
    _check_outputs(model, values, [(name, (N, k)) for name in names])
    return GraphSummary(ops, macs, acts, names)


PORTABLE_INPUTS = ("points", "logits", "targets", "temperature")
PORTABLE_OUTPUTS = ("deformed", "linear")


def check_portable_graph(model_bytes, k):
    """Raise :class:`GraphRejected` unless ``model_bytes`` is an exported portable MLS
    graph: ``points[N, 3], (logits[N, k],) targets[k, 3], temperature[] ->
    deformed[N, 3], linear[N, 3, 3]`` (the PORTABLE profile).

    returns : GraphSummary (outputs: the output names)
    """
    model = _read(model_bytes, PORTABLE_ITEMSIZE)
    shapes = {"points": ((N, 3), False), "logits": ((N, k), False),
              "targets": ((k, 3), True), "temperature": ((), True)}
    names = tuple(i.name for i in model.inputs)
    if names not in (PORTABLE_INPUTS, tuple(n for n in PORTABLE_INPUTS if n != "logits")):
        _fail(f"inputs are ({', '.join(names)}), expected ({', '.join(PORTABLE_INPUTS)}) "
              "or the same without logits")
    values, ops, macs, acts = _walk(model, k, PORTABLE,
                                    [(n, *shapes[n]) for n in names])
    outputs = tuple(o.name for o in model.outputs)
    if outputs != PORTABLE_OUTPUTS:
        _fail(f"outputs are ({', '.join(outputs)}), expected ({', '.join(PORTABLE_OUTPUTS)})")
    _check_outputs(model, values, [("deformed", (N, 3)), ("linear", (N, 3, 3))])
    return GraphSummary(ops, macs, acts, outputs)
