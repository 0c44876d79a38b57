"""The per-shape trainer, with two objectives.

``objective="paper"`` - each control point is its own class. The network sees only the
k control points; cross-entropy pushes the weight of control point i to 1 at its own
position and the smoothness of the MLP shapes the field everywhere else. Training stops
at ``max_steps`` or as soon as every control point is classified as itself with softmax
confidence >= ``target_confidence`` (at temperature 1).

``objective="surface"`` (the default) - the same cross-entropy at the control points,
plus, on area-weighted samples of the asset's surface (:mod:`.surface`), the KL
divergence from target weights t_i(x) ∝ 1 / (d_i(x)² + h²) (``kernel="inverse"``, the
default; ``"exponential"``: t_i ∝ exp(-d_i / h)), d_i the shortest-path distance from
control point i along a k-NN graph of the samples and h = ``softening`` × the
normalisation scale; optionally the Dirichlet energy of the weights along the graph's
edges (``smooth_weight``). It runs a fixed number of steps on minibatches of samples, then
chooses the rig's default temperature by the rule of :mod:`.temperature_rule` (the
largest T in [0.1, 10] at which every control point keeps weight >= ``target_confidence``
on itself; its default is ``DEFAULT_CONFIDENCE["surface"]``), and a blend-lock radius for
each control point, ``lock`` (0.5) × its distance to the nearest other control point.
The runtime's blend lock (:mod:`neuralmls.runtime.lock`) makes each control point's
weight exactly 1 at its own position at and below that temperature, and lifts it by no
more than its deficit there above it, so the temperature rule can aim at a smooth field
rather than at reaching the control points.
"""

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .temperature_rule import RULE_RANGE, default_confidence, rule_text, self_weights
from .surface import TARGET_KERNELS, graph_distances, knn_graph, sample_surface, target_weights
from .weightnet import HIDDEN, WeightNet, bbox_normalization


OBJECTIVES = ("surface", "paper")
PAPER_MAX_STEPS = 2000
SURFACE_STEPS = 200


LOCK_RULE = ("blend lock, radius = lock x the distance from each control point to its nearest "
             "other one; exact at and below the default temperature")
DEFAULT_LOCK = {"paper": 0.0, "surface": 0.5}  # <= 0.5: no two locks overlap


def lock_radii(control_points, fraction):
    """The rig's lock radii: ``fraction`` × each control point's distance to its nearest
    other control point (0 for a single control point, or where two coincide).

    control_points : (k, 3) float; returns : (k,) float64
    """
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    if len(cps) < 2 or not fraction:
        return np.zeros(len(cps))
    d = np.sqrt(((cps[:, None, :] - cps[None, :, :]) ** 2).sum(axis=2))
    np.fill_diagonal(d, np.inf)
    return float(fraction) * d.min(axis=1)


def choose_temperature(logits, confidence, lo=RULE_RANGE[0], hi=RULE_RANGE[1], iterations=40):
    """The largest T in [lo, hi] at which softmax(logits / T)[i, i] >= confidence for all i.

    logits : (k, k) tensor, the network at the control points
    returns : float; ``lo`` when even that fails (some control point is not its own
    argmax), ``hi`` when every T passes. The own weight of an argmax class falls
    monotonically with T, so bisection on log T finds the boundary.
    """
    def ok(t):
        return float(torch.softmax(logits / t, dim=1).diagonal().min()) >= confidence
    if ok(hi):
        return hi
    if not ok(lo):
        return lo
    a, b = math.log(lo), math.log(hi)
    for _ in range(iterations):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if ok(math.exp(mid)) else (a, mid)
    return max(lo, math.floor(math.exp(a) * 1e4) / 1e4)  # rounded down: the rule still holds



class ConfigError(ValueError):
    """A training setting out of its range; the message names the CLI flag."""


@dataclass
class TrainConfig:
    """Training settings (all recorded in the rig)."""

    max_steps: int = None  # None: 2000 for "paper" (it stops early), 200 for "surface"
    lr: float = 3e-4
    target_confidence: float = None  # None: DEFAULT_CONFIDENCE[objective] (temperature_rule)
    seed: int = 0
    fourier_frequencies: int = 0  # 0 = no Fourier encoding (the paper's default)
    fourier_sigma: float = 1.0
    hidden: int = HIDDEN
    threads: int = 0  # 0 = torch's default
    objective: str = "surface"  # "surface" (default) or "paper" (control points only)
    samples: int = 2048  # surface samples (surface objective)
    batch: int = 64  # samples per step
    neighbours: int = 8  # k-NN graph of the samples
    fit_weight: float = 1.0  # KL(graph-distance target || weights) on the samples
    smooth_weight: float = 0.0  # Dirichlet energy of the weights over k-NN edges
    softening: float = 0.3  # target width h as a fraction of the normalisation scale
    kernel: str = "inverse"  # target 1/(d² + h²) ("inverse") or exp(-d/h) ("exponential")
    lock: float = None  # lock radius / nearest other control point; None: 0 "paper", 0.5 "surface"

    def __post_init__(self):
        if self.max_steps is None:
            self.max_steps = PAPER_MAX_STEPS if self.objective == "paper" else SURFACE_STEPS
        if self.target_confidence is None:
            self.target_confidence = default_confidence(self.objective)
        if self.lock is None:
            self.lock = DEFAULT_LOCK.get(self.objective, 0.0)

    def validate(self):
        """ConfigError unless every setting is in its range (TRAIN_LIMITS): bounded time
        and memory whatever a command line or a batch manifest asks for."""
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"--objective must be one of {', '.join(OBJECTIVES)}, "
                             f"got {self.objective!r}")
        if self.kernel not in TARGET_KERNELS:
            raise ConfigError(f"kernel must be one of {', '.join(TARGET_KERNELS)}, "
                              f"got {self.kernel!r}")
        for name, (kind, lo, hi, flag) in TRAIN_LIMITS.items():
            value = getattr(self, name)
            ok_type = (isinstance(value, int) if kind is int
                       else isinstance(value, (int, float))) and not isinstance(value, bool)
            if not ok_type or not np.isfinite(value) or not lo <= value <= hi:
                raise ConfigError(f"{flag} must be {'a whole' if kind is int else 'a'} number in "
                                 f"[{lo:g}, {hi:g}], got {value!r}")
        if not self.lr > 0 or not 0 < self.target_confidence < 1 or not self.fourier_sigma > 0:
            bad = ("--lr", self.lr) if not self.lr > 0 else (
                ("--confidence", self.target_confidence) if not 0 < self.target_confidence < 1
                else ("--fourier-sigma", self.fourier_sigma))
            raise ConfigError(f"{bad[0]} must be > 0{' and < 1' if bad[0] == '--confidence' else ''}"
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
    "samples": (int, 1, 65_536, "samples"),
    "batch": (int, 1, 65_536, "batch"),
    "neighbours": (int, 1, 64, "neighbours"),
    "fit_weight": (float, 0.0, 1e6, "fit_weight"),
    "smooth_weight": (float, 0.0, 1e6, "smooth_weight"),
    "softening": (float, 1e-6, 100.0, "softening"),
    "lock": (float, 0.0, 0.5, "lock"),  # <= 0.5: no two locks overlap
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
    temperature: float = 1.0  # the default temperature this training chose for the rig
    lock_radius: list = field(default_factory=list)  # (k,) lock radii (LOCK_RULE), asset space
    control_logits: np.ndarray = None  # (k, k) the network at the control points
    temperature_rule_met: bool = True  # False: the surface rule failed even at its lowest T
    # set by whoever exports the rig (neuralmls.service.train_rig), recorded as given:
    given_temperature: float = None  # the rig's default temperature when given (-t)
    pose: str = None  # which pose of the asset the points were at (skinned assets)
    warnings: list = field(default_factory=list)  # about the inputs (control points far off)

    def default_temperature(self):
        """The rig's default temperature: the given one, else the one the rule chose."""
        return self.temperature if self.given_temperature is None else self.given_temperature

    def record(self):
        """JSON-ready training record for the rig manifest."""
        t = self.default_temperature()
        conf = (None if self.control_logits is None
                else float(self_weights(self.control_logits, t).min()))
        return {
            **{k: v for k, v in asdict(self.config).items() if k != "threads"},
            "steps": self.steps,
            "final_loss": self.final_loss,
            "loss_curve": self.loss_curve,
            "confidence": self.confidence,
            "stopped_early": self.stopped_early,
            "temperature": self.temperature,
            "temperature_rule": rule_text(self.config.objective, self.config.target_confidence),
            "temperature_rule_met": self.temperature_rule_met,
            "temperature_given": self.given_temperature is not None,
            "default_min_confidence": conf,  # min self-weight at the rig's default T
            **({"pose": self.pose} if self.pose else {}),
            "warnings": list(self.warnings),
            **({"lock_rule": LOCK_RULE} if any(self.lock_radius) else {}),
            "seconds": round(self.seconds, 3),
            "torch_version": torch.__version__,
        }


class SurfaceTerms:
    """The surface objective's data: samples, their k-NN graph and target weights.

    samples : (m, 3) float32 tensor; index, length : (m, K) k-NN graph
    target : (m, k) float32 target weights of the graph distances (rows sum to 1)
    """

    def __init__(self, cps, rest_points, triangles, config, scale=1.0):
        pts = sample_surface(rest_points, triangles, config.samples, config.seed)
        self.samples = torch.as_tensor(pts, dtype=torch.float32)
        self.index, self.length = knn_graph(self.samples, config.neighbours)
        sources = torch.as_tensor(cps, dtype=torch.float32)
        dist = graph_distances(self.samples, self.index, self.length, sources)
        spacing = float(self.length[:, 0].median()) if self.length.numel() else 1.0
        self.target = target_weights(dist, max(spacing, config.softening * scale),
                                     config.kernel)

    def loss(self, model, rows, config, control_points=None):
        """fit_weight · KL(target || w) + smooth_weight · Dirichlet over the rows' edges,
        plus, given ``control_points`` (k, 3) tensor, the cross-entropy of control point i
        as class i; one forward pass over all of them."""
        n = len(rows)
        parts = [self.samples[rows]]
        smooth = bool(self.index.shape[1] and config.smooth_weight)
        if smooth:
            col = rows % self.index.shape[1]
            parts.append(self.samples[self.index[rows, col]])
        if control_points is not None:
            parts.append(control_points)
        logits = model(torch.cat(parts))
        total = 0.0
        if control_points is not None:
            k = len(control_points)
            total = nn.functional.cross_entropy(logits[-k:], torch.arange(k))
        if smooth:
            w = torch.softmax(logits[:2 * n], dim=1)
            wa, wb = w[:n], w[n:]
            total = total + config.smooth_weight * (
                ((wa - wb) ** 2).sum(dim=1) / (self.length[rows, col] ** 2 + 1e-12)).mean() \
                * float(self.length.median()) ** 2
        if config.fit_weight:
            t = self.target[rows]
            logp = torch.log_softmax(logits[:n], dim=1)
            total = total + config.fit_weight * (t * (torch.log(t + 1e-12) - logp)).sum(dim=1).mean()
        return total


def train_weightnet(control_points, rest_points, config=None, progress=False, triangles=None):
    """Train a WeightNet for one shape.

    control_points : (k, 3) float, asset space
    rest_points : (n, 3) float, the asset's points: the normalisation box, and for the
        surface objective the surface (with ``triangles``) or the point cloud itself
    config : TrainConfig
    progress : show a tqdm progress bar on stderr
    triangles : (t, 3) int indices into rest_points (meshes and soups), or None
    returns : TrainResult
    """
    config = config or TrainConfig()
    config.validate()
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    rest = np.asarray(rest_points, dtype=np.float64).reshape(-1, 3)
    k = len(cps)
    center, scale = bbox_normalization(np.vstack([rest, cps]))

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    start = time.perf_counter()
    model = WeightNet(k, center, scale, hidden=config.hidden,
                      fourier_frequencies=config.fourier_frequencies,
                      fourier_sigma=config.fourier_sigma, generator=generator)
    surface = SurfaceTerms(cps, rest, triangles, config, scale) if config.objective == "surface" else None
    x = torch.as_tensor(cps, dtype=torch.float32)
    steps, stopped_early, curve = _optimise(model, surface, x, config, progress)
    return _result(model, surface, x, cps, config, steps, stopped_early, curve, start)


def _optimise(model, surface, x, config, progress):
    """Adam steps on the paper's cross-entropy (``surface`` None: stops early once every
    control point has ``target_confidence`` on itself) or the surface objective (a fixed
    step count); returns (steps, stopped_early, loss curve [[step, loss]])."""
    batch_gen = torch.Generator().manual_seed(config.seed + 1)
    labels = torch.arange(len(x))
    # the surface objective's fixed step count makes the optimiser step a large share of
    # its time: the fused (single-kernel) Adam, ~2x faster on CPU; the paper objective keeps
    # the plain one (its results stay those of the reference loop)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr,
                                 **({} if surface is None else {"fused": True}))
    loss_fn = nn.CrossEntropyLoss()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=config.max_steps, desc="train", unit="step", leave=False)
    every = max(1, config.max_steps // 200)
    curve = []
    steps, stopped_early = 0, False
    with torch.no_grad():
        conf = torch.softmax(model(x), dim=1).diagonal()
    try:
        while steps < config.max_steps:
            if surface is None and float(conf.min()) >= config.target_confidence:
                stopped_early = True
                break
            if surface is None:
                loss = loss_fn(model(x), labels)
            else:
                rows = torch.randint(len(surface.samples), (min(config.batch, len(surface.samples)),),
                                     generator=batch_gen)
                loss = surface.loss(model, rows, config, control_points=x)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            shown = bar is not None and steps % 10 == 0
            if surface is None or shown:  # early stop (paper), or the bar's min_conf
                with torch.no_grad():
                    conf = torch.softmax(model(x), dim=1).diagonal()
            if steps % every == 0 or steps == 1:
                curve.append([steps, loss.item()])
            if bar is not None:
                bar.update(1)
                if shown:
                    bar.set_postfix(loss=f"{loss.item():.4f}", min_conf=f"{float(conf.min()):.3f}")
    finally:
        if bar is not None:
            bar.close()
    return steps, stopped_early, curve


def _result(model, surface, x, cps, config, steps, stopped_early, curve, start):
    """The trained model in eval mode, its final loss and confidences, the rule's default
    temperature (surface objective; the paper's T = 1) and the lock radii: a TrainResult."""
    model.eval()
    with torch.no_grad():
        logits = model(x)
        final_loss = float(nn.CrossEntropyLoss()(logits, torch.arange(len(x))))
        conf = torch.softmax(logits, dim=1).diagonal()
    if not curve or curve[-1][0] != steps:
        curve.append([steps, final_loss])
    temperature, rule_met = 1.0, True
    if surface is not None:
        temperature = choose_temperature(logits, config.target_confidence)
        rule_met = bool(self_weights(logits.numpy(), RULE_RANGE[0]).min()
                        >= config.target_confidence)
    return TrainResult(model=model, config=config, steps=steps, final_loss=final_loss,
                       loss_curve=curve, confidence=[float(c) for c in conf],
                       stopped_early=stopped_early, seconds=time.perf_counter() - start,
                       temperature=temperature, temperature_rule_met=rule_met,
                       control_logits=logits.numpy().astype(np.float64),
                       lock_radius=[float(r) for r in lock_radii(cps, config.lock)])
