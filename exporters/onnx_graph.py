"""The ONNX weighting graph, built node by node from a trained WeightNet.

Its inputs and outputs are :mod:`neuralmls.runtime.signature`'s.

Writing the graph explicitly (rather than tracing) keeps it small, pinned to one
opset, and identical for identical parameters.
"""

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from neuralmls.runtime.signature import (INPUT_POINTS, INPUT_TEMPERATURE, INPUTS, OUTPUT_LOGITS,
                                         OUTPUT_WEIGHTS, OUTPUTS, shape)

OPSET = 17


def _init(name, array):
    return numpy_helper.from_array(np.array(array, dtype=np.float32, order="C"), name)


def build_weight_graph(model, producer_version="0"):
    """ONNX ModelProto equivalent to ``softmax(model(points) / temperature)``.

    model : training.WeightNet (its parameters are read, it is not traced)
    """
    sd = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    k = model.k
    inits = [_init("center", sd["center"].reshape(1, 3)),
             _init("inv_scale", sd["inv_scale"].reshape(())),
             _init("W0", sd["layers.0.weight"]), _init("b0", sd["layers.0.bias"]),
             _init("W1", sd["layers.1.weight"]), _init("b1", sd["layers.1.bias"]),
             _init("W2", sd["layers.2.weight"]), _init("b2", sd["layers.2.bias"])]
    nodes = [helper.make_node("Sub", [INPUT_POINTS, "center"], ["centered"]),
             helper.make_node("Mul", ["centered", "inv_scale"], ["u"])]
    feature = "u"
    if model.fourier_b is not None:
        b_t = (2.0 * np.pi) * sd["fourier_b"].astype(np.float64).T  # (3, m), 2π folded in
        inits.append(_init("fourier_2pi_bt", b_t))
        nodes += [helper.make_node("MatMul", ["u", "fourier_2pi_bt"], ["proj"]),
                  helper.make_node("Cos", ["proj"], ["cos_proj"]),
                  helper.make_node("Sin", ["proj"], ["sin_proj"]),
                  helper.make_node("Concat", ["cos_proj", "sin_proj"], ["fourier"], axis=1)]
        feature = "fourier"
    nodes += [helper.make_node("Gemm", [feature, "W0", "b0"], ["h0_pre"], transB=1),
              helper.make_node("Relu", ["h0_pre"], ["h0"]),
              helper.make_node("Gemm", ["h0", "W1", "b1"], ["h1_pre"], transB=1),
              helper.make_node("Relu", ["h1_pre"], ["h1"]),
              helper.make_node("Gemm", ["h1", "W2", "b2"], [OUTPUT_LOGITS], transB=1),
              helper.make_node("Div", [OUTPUT_LOGITS, INPUT_TEMPERATURE], ["scaled"]),
              helper.make_node("Softmax", ["scaled"], [OUTPUT_WEIGHTS], axis=1)]
    graph = helper.make_graph(
        nodes, "neuralmls_weights",
        inputs=[helper.make_tensor_value_info(name, TensorProto.FLOAT, shape(dims, k))
                for name, dims in INPUTS],
        outputs=[helper.make_tensor_value_info(name, TensorProto.FLOAT, shape(dims, k))
                 for name, dims in OUTPUTS],
        initializer=inits)
    proto = helper.make_model(graph, producer_name="neuralmls", producer_version=producer_version,
                              opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = 8  # ONNX IR for opset 17; readable by onnxruntime >= 1.12
    onnx.checker.check_model(proto, full_check=True)
    return proto
