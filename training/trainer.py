"""The per-shape trainer: each control point is its own class.

The network sees only the k control points. Cross-entropy pushes the weight of
control point i to 1 at its own position; the smoothness of the MLP shapes the
field everywhere else. Training stops at ``max_steps`` or as soon as every control
point is classified as itself with softmax confidence >= ``target_confidence``
(at temperature 1).
"""

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .weightnet import HIDDEN, WeightNet, bbox_normalization


@dataclass
class TrainConfig:
    """Training settings (all recorded in the rig)."""

    max_steps: int = 2000
    lr: float = 3e-4
    target_confidence: float = 0.99
    seed: int = 0
    fourier_frequencies: int = 0  # 0 = no Fourier encoding (the paper's default)
    fourier_sigma: float = 1.0
    hidden: int = HIDDEN
    threads: int = 0  # 0 = torch's default

    def validate(self):
        """UsageError unless every setting is in its range (TRAIN_LIMITS): bounded time
        and memory whatever a command line or a batch manifest asks for."""
        from neuralmls.errors import UsageError
        for name, (kind, lo, hi, flag) in TRAIN_LIMITS.items():
            value = getattr(self, name)
            ok_type = (isinstance(value, int) if kind is int
                       else isinstance(value, (int, float))) and not isinstance(value, bool)
            if not ok_type or not np.isfinite(value) or not lo <= value <= hi:
                raise UsageError(f"{flag} must be {'a whole' if kind is int else 'a'} number in "
                                 f"[{lo:g}, {hi:g}], got {value!r}")
        if not self.lr > 0 or not 0 < self.target_confidence < 1 or not self.fourier_sigma > 0:
            bad = ("--lr", self.lr) if not self.lr > 0 else (
                ("--confidence", self.target_confidence) if not 0 < self.target_confidence < 1
                else ("--fourier-sigma", self.fourier_sigma))
            raise UsageError(f"{bad[0]} must be > 0{' and < 1' if bad[0] == '--confidence' else ''}"
                             f", got {bad[1]!r}")


# (type, lowest, highest, option): the first Fourier layer holds 2·M·hidden weights, so M
# bounds memory (M = 4096: 32 MB); steps bound time.
TRAIN_LIMITS = {
    "max_steps": (int, 0, 1_000_000, "--steps"),
    "lr": (float, 0.0, 10.0, "--lr"),
    "target_confidence": (float, 0.0, 1.0, "--confidence"),
    "seed": (int, 0, 2**63 - 1, "--seed"),
    "fourier_frequencies": (int, 0, 4096, "--fourier-frequencies"),
    "fourier_sigma": (float, 0.0, 1e6, "--fourier-sigma"),
    "hidden": (int, 1, 8192, "hidden"),
    "threads": (int, 0, 4096, "threads"),
}


@dataclass
class TrainResult:
    model: WeightNet
    config: TrainConfig
    steps: int
    final_loss: float
    loss_curve: list = field(default_factory=list)  # (step, loss) pairs, subsampled
    confidence: list = field(default_factory=list)  # per control point, at T = 1
    stopped_early: bool = False
    seconds: float = 0.0

    def record(self):
        """JSON-ready training record for the rig manifest."""
        return {
            **{k: v for k, v in asdict(self.config).items() if k != "threads"},
            "steps": self.steps,
            "final_loss": self.final_loss,
            "loss_curve": self.loss_curve,
            "confidence": self.confidence,
            "stopped_early": self.stopped_early,
            "seconds": round(self.seconds, 3),
            "torch_version": torch.__version__,
        }


def train_weightnet(control_points, rest_points, config=None, progress=False):
    """Train a WeightNet for one shape.

    control_points : (k, 3) float, asset space
    rest_points : (n, 3) float, the asset's points (only their bounding box is used)
    config : TrainConfig
    progress : show a tqdm progress bar on stderr
    returns : TrainResult
    """
    config = config or TrainConfig()
    config.validate()
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    k = len(cps)
    center, scale = bbox_normalization(np.vstack([np.asarray(rest_points).reshape(-1, 3), cps]))

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    model = WeightNet(k, center, scale, hidden=config.hidden,
                      fourier_frequencies=config.fourier_frequencies,
                      fourier_sigma=config.fourier_sigma, generator=generator)
    x = torch.as_tensor(cps, dtype=torch.float32)
    labels = torch.arange(k)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    loss_fn = nn.CrossEntropyLoss()

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=config.max_steps, desc="train", unit="step", leave=False)
    every = max(1, config.max_steps // 200)
    curve = []
    start = time.perf_counter()
    steps, stopped_early = 0, False
    with torch.no_grad():
        conf = torch.softmax(model(x), dim=1).diagonal()
    try:
        while steps < config.max_steps:
            if float(conf.min()) >= config.target_confidence:
                stopped_early = True
                break
            logits = model(x)
            loss = loss_fn(logits, labels)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            with torch.no_grad():
                conf = torch.softmax(model(x), dim=1).diagonal()
            if steps % every == 0 or steps == 1:
                curve.append([steps, loss.item()])
            if bar is not None:
                bar.update(1)
                if steps % 10 == 0:
                    bar.set_postfix(loss=f"{loss.item():.4f}", min_conf=f"{float(conf.min()):.3f}")
    finally:
        if bar is not None:
            bar.close()
    model.eval()
    with torch.no_grad():
        logits = model(x)
        final_loss = float(loss_fn(logits, labels))
        conf = torch.softmax(logits, dim=1).diagonal()
    if not curve or curve[-1][0] != steps:
        curve.append([steps, final_loss])
    return TrainResult(model=model, config=config, steps=steps, final_loss=final_loss,
                       loss_curve=curve, confidence=[float(c) for c in conf],
                       stopped_early=stopped_early, seconds=time.perf_counter() - start)
