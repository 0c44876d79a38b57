"""Per-shape training of the NeuralMLS weight network (requires torch: ``train`` extra)."""

from .threads import TRAINING_THREADS, torch_threads
from .trainer import ConfigError, TrainConfig, TrainResult, train_weightnet
from .weightnet import WeightNet, bbox_normalization

__all__ = ["TRAINING_THREADS", "ConfigError", "TrainConfig", "TrainResult", "WeightNet",
           "bbox_normalization",
           "torch_threads", "train_weightnet"]
