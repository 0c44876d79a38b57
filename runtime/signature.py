"""The weighting graph's signature, stated once: what an exporter writes and every
weight engine reads (N is dynamic, k the rig's control-point count)::

    points       float32 [N, 3]  positions in the rig's space
    temperature  float32 []      softmax temperature T > 0
    weights      float32 [N, k]  softmax(logits / T), rows sum to 1
    logits       float32 [N, k]  raw network output (optional: lets a runtime cache the
                                 MLP work and apply any temperature with a softmax)
"""

INPUT_POINTS = "points"
INPUT_TEMPERATURE = "temperature"
OUTPUT_WEIGHTS = "weights"
OUTPUT_LOGITS = "logits"

DTYPE = "float32"
# name -> shape ("N" the batch axis, "k" the control points); inputs in graph order
INPUTS = ((INPUT_POINTS, ("N", 3)), (INPUT_TEMPERATURE, ()))
OUTPUTS = ((OUTPUT_WEIGHTS, ("N", "k")), (OUTPUT_LOGITS, ("N", "k")))
REQUIRED_OUTPUTS = (OUTPUT_WEIGHTS,)
INPUT_NAMES = tuple(name for name, _ in INPUTS)


def shape(dims, k):
    """A signature shape with k filled in: ("N", "k") -> ["N", k]."""
    return [k if d == "k" else d for d in dims]
