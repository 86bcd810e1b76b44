"""Actor and critic as in the paper: two hidden layers of 256 tanh units, orthogonal initialisation.

The actor's mean is ``a_max * tanh(W h + b)`` (the authors' bounded mean); its standard deviation is a
learned, state-independent ``exp(log_std)``. The critic outputs one value.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _layer(n_in: int, n_out: int, gain: float) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    size = n_in
    for width in hidden:
        layers += [_layer(size, width, math.sqrt(2.0)), nn.Tanh()]
        size = width
    layers.append(_layer(size, n_out, out_gain))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Gaussian policy: mean ``a_max tanh(f(s))`` of shape (B, A), std ``exp(log_std)`` of shape (A,)."""

    def __init__(self, obs_size: int, action_size: int, action_max: float, hidden: tuple[int, ...], log_std: float):
        super().__init__()
        self.body = mlp(obs_size, action_size, hidden, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((action_size,), float(log_std)))
        self.register_buffer("action_max", torch.tensor(float(action_max)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_max * torch.tanh(self.body(obs))

    def std(self) -> torch.Tensor:
        return self.log_std.exp()

    def linear_layers(self) -> list[nn.Linear]:
        """The mean's affine layers, input first (what a policy's ``w0, b0, ...`` hold)."""
        return [m for m in self.body if isinstance(m, nn.Linear)]


class Critic(nn.Module):
    """State value V(s), shape (B,)."""

    def __init__(self, obs_size: int, hidden: tuple[int, ...]):
        super().__init__()
        self.body = mlp(obs_size, 1, hidden, out_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(obs).squeeze(-1)
