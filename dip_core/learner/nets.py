"""Small network building blocks shared by the agent and the reward model.

``EnsembleMLP`` holds ``k`` independent MLPs as stacked weights and evaluates all of them in one
batched matrix multiply per layer (``torch.baddbmm``). The twin Q-network is an ensemble of 2, the
reward ensemble one of ``k``, and the actor one of 1. Weights are initialised from an explicit
``torch.Generator`` so a run is reproducible from its seed.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class EnsembleLinear(nn.Module):
    """``k`` independent affine maps: input (k, B, in) -> output (k, B, out)."""

    def __init__(self, k: int, in_features: int, out_features: int, generator: torch.Generator):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        w = (torch.rand(k, in_features, out_features, generator=generator) * 2 - 1) * bound
        b = (torch.rand(k, 1, out_features, generator=generator) * 2 - 1) * bound
        self.weight = nn.Parameter(w)
        self.bias = nn.Parameter(b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """``k`` MLPs with ReLU hidden layers evaluated together.

    ``forward`` accepts (B, in) (shared by all members) or (k, B, in) (one batch per member) and
    returns (k, B, out).
    """

    def __init__(
        self,
        k: int,
        in_features: int,
        hidden: int,
        out_features: int,
        n_hidden: int,
        generator: torch.Generator,
    ):
        super().__init__()
        if k < 1 or n_hidden < 1:
            raise ValueError(f"EnsembleMLP needs k >= 1 and n_hidden >= 1, got k={k}, {n_hidden=}")
        self.k = k
        sizes = [in_features] + [hidden] * n_hidden + [out_features]
        self.layers = nn.ModuleList(
            EnsembleLinear(k, a, b, generator) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.k, -1, -1)
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return self.layers[-1](x)


def seeded_generator(seed: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed`` (used for weight initialisation)."""
    g = torch.Generator()
    g.manual_seed(int(seed))
    return g
