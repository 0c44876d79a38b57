"""A small ONNX graph builder: node names, constants and elementwise arithmetic.

The portable graphs (:mod:`neuralmls.exporters.portable_graph`) are long chains of
elementwise operations on per-point columns ``[N, 1]``; writing each as a helper call
keeps their code next to the numpy it mirrors (``runtime/mls.py``, ``runtime/lock.py``).
Python numbers passed as operands become [1, 1] constants of the builder's current dtype.
"""

import numpy as np
from onnx import TensorProto, helper, numpy_helper

DTYPES = {np.dtype(np.float32): TensorProto.FLOAT, np.dtype(np.float64): TensorProto.DOUBLE,
          np.dtype(np.int64): TensorProto.INT64, np.dtype(np.bool_): TensorProto.BOOL}


def _binary(op_type):
    """A :class:`GraphBuilder` method ``(a, b)`` appending one ``op_type`` node."""
    def method(self, a, b):
        return self.op(op_type, [a, b])
    method.__name__ = method.__qualname__ = op_type
    method.__doc__ = f"One {op_type} node of a and b; returns its output's name."
    return method


class GraphBuilder:
    """Nodes and initializers of one graph, with unique names under ``prefix``.

    dtype : numpy dtype of the constants made from Python numbers (switch it per section)
    """

    def __init__(self, prefix="", dtype=np.float64):
        self.prefix, self.dtype = prefix, np.dtype(dtype)
        self.nodes, self.initializers = [], []
        self._count = 0
        self._constants = {}

    def name(self, hint):
        self._count += 1
        return f"{self.prefix}{hint}_{self._count}"

    def const(self, value, dtype=None, hint="c"):
        """The name of an initializer holding ``value`` (shared between equal constants)."""
        arr = np.ascontiguousarray(np.asarray(value, dtype=dtype or self.dtype))
        key = (arr.dtype.str, arr.shape, arr.tobytes())
        if key not in self._constants:
            name = self.name(hint)
            self.initializers.append(numpy_helper.from_array(arr, name))
            self._constants[key] = name
        return self._constants[key]

    def _operand(self, x):
        # a number becomes a [1, 1] constant: onnxruntime broadcasts a rank-0 operand
        # against an [N, 1] column through a generic path ~10-40x slower (measured)
        if isinstance(x, (int, float, np.floating, np.integer)):
            return self.const(np.full((1, 1), x))
        return x

    def op(self, op_type, inputs, outputs=1, hint=None, **attributes):
        """Append a node; returns its output name (or the list of names, outputs > 1)."""
        names = ([self.name(hint or op_type.lower()) for _ in range(outputs)]
                 if isinstance(outputs, int) else list(outputs))
        self.nodes.append(helper.make_node(op_type, [self._operand(i) for i in inputs], names,
                                           **attributes))
        return names[0] if len(names) == 1 else names

    # elementwise operations, named as numpy names them (broadcasting as ONNX does)
    add, sub, mul, div = map(_binary, ("Add", "Sub", "Mul", "Div"))
    maximum, minimum, matmul = map(_binary, ("Max", "Min", "MatMul"))
    less, greater, less_equal = map(_binary, ("Less", "Greater", "LessOrEqual"))
    both, either = map(_binary, ("And", "Or"))  # of boolean tensors

    def neg(self, a):
        return self.op("Neg", [a])

    def sqrt(self, a):
        return self.op("Sqrt", [a])

    def square(self, a):
        return self.op("Mul", [a, a])

    def where(self, cond, a, b):
        return self.op("Where", [cond, a, b])

    def cast(self, a, dtype):
        return self.op("Cast", [a], to=DTYPES[np.dtype(dtype)])

    def total(self, *terms):
        """Sum of several operands."""
        acc = terms[0]
        for t in terms[1:]:
            acc = self.add(acc, t)
        return acc

    def dot(self, a, b):
        """Σ a_i b_i over two equal-length lists of operands."""
        return self.total(*(self.mul(x, y) for x, y in zip(a, b, strict=True)))

    def columns(self, x, count):
        """The ``count`` columns [N, 1] of an [N, count] tensor."""
        if count == 1:
            return [x]
        return self.op("Split", [x], outputs=count, hint="col", axis=1)

    def concat(self, parts, axis=1):
        return parts[0] if len(parts) == 1 else self.op("Concat", list(parts), axis=axis)
