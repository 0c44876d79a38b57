"""Per-shape training of the NeuralMLS weight network (requires torch: ``train`` extra).

The torch-free :mod:`.temperature_rule` (the default-temperature rule and its
confidence) imports without torch, so ``train --help`` can state its defaults; every
other name is imported from its module, with torch, on first use.
"""

import importlib

from .temperature_rule import DEFAULT_CONFIDENCE, RULE_RANGE

_HOMES = {"TRAINING_THREADS": ".threads", "torch_threads": ".threads",
          "ConfigError": ".trainer", "TrainConfig": ".trainer", "TrainResult": ".trainer",
          "train_weightnet": ".trainer", "WeightNet": ".weightnet",
          "bbox_normalization": ".weightnet"}


def __getattr__(name):
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["DEFAULT_CONFIDENCE", "RULE_RANGE", "TRAINING_THREADS", "ConfigError", "TrainConfig",
           "TrainResult", "WeightNet", "bbox_normalization", "torch_threads", "train_weightnet"]
