"""Small fully connected networks used by the field heads."""

from __future__ import annotations

from torch import nn


def make_mlp(in_dim: int, hidden: int, hidden_layers: int, out_dim: int, negative_slope: float = 0.0) -> nn.Sequential:
    """``in_dim -> [hidden, activation] * hidden_layers -> out_dim`` (no output activation).

    ``hidden_layers`` counts hidden layers as the paper does: 1 gives Linear-ReLU-Linear. The
    activation is ReLU, or with ``negative_slope > 0`` a leaky ReLU of that slope below 0.
    """
    if hidden_layers < 0 or in_dim < 1 or out_dim < 1 or (hidden_layers > 0 and hidden < 1):
        raise ValueError(f"bad MLP sizes: in={in_dim} hidden={hidden}x{hidden_layers} out={out_dim}")
    if not 0.0 <= negative_slope < 1.0:
        raise ValueError(f"MLP negative_slope must be in [0, 1), got {negative_slope}")
    layers = []
    d = in_dim
    for _ in range(hidden_layers):
        act = nn.LeakyReLU(negative_slope, inplace=True) if negative_slope > 0 else nn.ReLU(inplace=True)
        layers += [nn.Linear(d, hidden), act]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)
