"""Per-shape training of the NeuralMLS weight network (requires torch: ``train`` extra)."""

from .trainer import TrainConfig, TrainResult, train_weightnet
from .weightnet import WeightNet, bbox_normalization

__all__ = ["TrainConfig", "TrainResult", "WeightNet", "bbox_normalization", "train_weightnet"]
