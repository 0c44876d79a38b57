"""WeightNet: the NeuralMLS weighting MLP.

    x (asset space, (n, 3)) -> (x - center) / scale -> [Fourier features] ->
    Linear(d, 1024) -> ReLU -> Linear(1024, 1024) -> ReLU -> Linear(1024, k) -> logits

The normalisation to the asset's bounding box (centre, scale) is part of the module,
and so of the exported graph, so every consumer passes asset-space points. The
optional random Fourier feature encoding maps the normalised point u to
[cos(2π B u), sin(2π B u)] with B ~ N(0, sigma²) of shape (frequencies, 3).
"""

import math

import numpy as np
import torch
from torch import nn

HIDDEN = 1024


def bbox_normalization(points):
    """Centre and scale that map the bounding box of ``points`` into [-1, 1]³.

    points : (n, 3) float
    returns : (center (3,) float64, scale float) with u = (x - center) / scale
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = (lo + hi) / 2.0
    scale = float((hi - lo).max() / 2.0)
    if not math.isfinite(scale) or scale <= 0:
        scale = 1.0
    return center, scale


class WeightNet(nn.Module):
    """MLP 3 -> 1024 -> 1024 -> k with ReLU; forward returns logits (n, k)."""

    def __init__(self, k, center, scale, hidden=HIDDEN, fourier_frequencies=0,
                 fourier_sigma=1.0, generator=None):
        super().__init__()
        self.k = int(k)
        self.register_buffer("center", torch.as_tensor(np.asarray(center), dtype=torch.float32))
        self.register_buffer("inv_scale", torch.tensor(1.0 / float(scale), dtype=torch.float32))
        self.fourier_frequencies = int(fourier_frequencies)
        self.fourier_sigma = float(fourier_sigma)
        if self.fourier_frequencies > 0:
            b = torch.randn(self.fourier_frequencies, 3, generator=generator) * self.fourier_sigma
            self.register_buffer("fourier_b", b)
            d_in = 2 * self.fourier_frequencies
        else:
            self.fourier_b = None
            d_in = 3
        self.layers = nn.ModuleList([nn.Linear(d_in, hidden), nn.Linear(hidden, hidden),
                                     nn.Linear(hidden, self.k)])

    def encode(self, x):
        """Asset-space points (n, 3) -> network input (n, d)."""
        u = (x - self.center) * self.inv_scale
        if self.fourier_b is None:
            return u
        proj = (2.0 * math.pi) * (u @ self.fourier_b.T)
        return torch.cat([torch.cos(proj), torch.sin(proj)], dim=1)

    def forward(self, x):
        h = self.encode(x)
        h = torch.relu(self.layers[0](h))
        h = torch.relu(self.layers[1](h))
        return self.layers[2](h)

    def weights(self, x, temperature=1.0):
        """softmax(logits / temperature), (n, k)."""
        return torch.softmax(self.forward(x) / temperature, dim=1)
