"""Small fully connected networks used by the field heads."""

from __future__ import annotations

from torch import nn


def make_mlp(in_dim: int, hidden: int, hidden_layers: int, out_dim: int) -> nn.Sequential:
    """``in_dim -> [hidden, ReLU] * hidden_layers -> out_dim`` (no output activation).

    ``hidden_layers`` counts hidden layers as the paper does: 1 gives Linear-ReLU-Linear.
    """
    if hidden_layers < 0 or in_dim < 1 or out_dim < 1 or (hidden_layers > 0 and hidden < 1):
        raise ValueError(f"bad MLP sizes: in={in_dim} hidden={hidden}x{hidden_layers} out={out_dim}")
    layers = []
    d = in_dim
    for _ in range(hidden_layers):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)
