"""The semantic SDF field: hash grid -> SDF MLP (SDF + geometry feature) -> colour and semantic heads.

Coordinates are the mapper's local frame in metres; the field normalises them into the unit cube
of its bounds before encoding. The SDF is in metres. Colour and semantic colour are in [0, 1]
(sigmoid outputs) and depend only on the geometry feature (no view direction), as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import torch
from torch import nn

from semslam.field.hashgrid import HashGridEncoding, HashGridSpec
from semslam.field.mlp import make_mlp
from semslam.geometry.shapes import check_shape


@dataclass(frozen=True)
class FieldSpec:
    """Sizes of the whole field. Hidden layer counts follow the paper (SDF 1, colour 3, semantic 2)."""

    grid: HashGridSpec = HashGridSpec()
    geo_feature_dim: int = 15
    sdf_hidden: int = 64
    sdf_hidden_layers: int = 1
    color_hidden: int = 64
    color_hidden_layers: int = 3
    semantic_hidden: int = 64
    semantic_hidden_layers: int = 2
    #: initial SDF everywhere (metres): positive so the whole volume starts as free space
    init_sdf: float = 0.1
    #: slope below 0 of the hidden layers' activation (0: ReLU; ``make_mlp``)
    negative_slope: float = 0.0


class SemanticSDFField(nn.Module):
    """Neural field over the box ``[bounds_min, bounds_max]`` (local frame, metres).

    ``sdf_and_feature(points (N, 3)) -> (sdf (N,), geo (N, G))``; ``color(geo) -> (N, 3)``;
    ``semantic(geo) -> (N, 3)``; ``forward(points) -> dict(sdf, rgb, sem)``. ``G`` is
    ``spec.geo_feature_dim``. Array arguments of the wrong shape raise ``ValueError`` naming them.
    """

    def __init__(self, spec: FieldSpec, bounds_min, bounds_max) -> None:
        super().__init__()
        self.spec = spec
        bmin = torch.as_tensor(bounds_min, dtype=torch.float32).reshape(3)
        bmax = torch.as_tensor(bounds_max, dtype=torch.float32).reshape(3)
        if not bool(torch.all(bmax > bmin)):
            raise ValueError(f"field bounds must have max > min, got {bmin.tolist()} .. {bmax.tolist()}")
        # One isotropic scale (the longest side) so grid cells are cubes in metres.
        extent = float((bmax - bmin).max())
        self.register_buffer("bounds_min", bmin)
        self.register_buffer("bounds_max", bmax)
        self.register_buffer("inv_extent", torch.tensor(1.0 / extent))
        self.encoding = HashGridEncoding(spec.grid)
        slope = spec.negative_slope
        self.sdf_net = make_mlp(
            self.encoding.output_dim, spec.sdf_hidden, spec.sdf_hidden_layers, 1 + spec.geo_feature_dim, slope
        )
        self.color_net = make_mlp(spec.geo_feature_dim, spec.color_hidden, spec.color_hidden_layers, 3, slope)
        self.semantic_net = make_mlp(spec.geo_feature_dim, spec.semantic_hidden, spec.semantic_hidden_layers, 3,
                                     slope)
        with torch.no_grad():
            # Start flat: a small SDF output layer and a positive bias (everything free space), so
            # the first depth-guided iterations carve surfaces instead of removing random blobs.
            last = self.sdf_net[-1]
            last.weight[0].mul_(0.01)
            last.bias[0] = spec.init_sdf

    def normalise(self, points: torch.Tensor) -> torch.Tensor:
        """Local-frame ``points: (N, 3)`` -> unit-cube coordinates ``(N, 3)``."""
        check_shape("SemanticSDFField.normalise", "points", points, ("N", 3))
        return (points - self.bounds_min) * self.inv_extent

    def sdf_and_feature(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """SDF ``(N,)`` metres and geometry feature ``(N, G)`` at local ``points: (N, 3)``."""
        check_shape("SemanticSDFField.sdf_and_feature", "points", points, ("N", 3))
        h = self.sdf_net(self.encoding(self.normalise(points)))
        return h[:, 0], h[:, 1:]

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """SDF ``(N,)`` metres at local ``points: (N, 3)``."""
        return self.sdf_and_feature(points)[0]

    def color(self, geo: torch.Tensor) -> torch.Tensor:
        """RGB ``(N, 3)`` in [0, 1] from geometry features ``geo: (N, G)``."""
        check_shape("SemanticSDFField.color", "geo", geo, ("N", "G"), {"G": self.spec.geo_feature_dim})
        return torch.sigmoid(self.color_net(geo))

    def semantic(self, geo: torch.Tensor) -> torch.Tensor:
        """Semantic colour ``(N, 3)`` in [0, 1] from geometry features ``geo: (N, G)``."""
        check_shape("SemanticSDFField.semantic", "geo", geo, ("N", "G"), {"G": self.spec.geo_feature_dim})
        return torch.sigmoid(self.semantic_net(geo))

    def forward(self, points: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``sdf (N,)``, ``rgb (N, 3)`` and ``sem (N, 3)`` at local ``points: (N, 3)``."""
        sdf, geo = self.sdf_and_feature(points)
        return {"sdf": sdf, "rgb": self.color(geo), "sem": self.semantic(geo)}

    def sdf_gradient(self, points: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
        """Central finite-difference SDF gradient ``(N, 3)`` at local ``points: (N, 3)``.

        Finite differences because the hash lookup gives no gradient to positions; ``eps`` in
        metres should be about a finest-level cell.
        """
        check_shape("SemanticSDFField.sdf_gradient", "points", points, ("N", 3))
        offs = torch.eye(3, device=points.device, dtype=points.dtype) * eps
        p = torch.cat(
            [points + offs[0], points - offs[0], points + offs[1], points - offs[1], points + offs[2], points - offs[2]]
        )
        s = self.sdf(p).view(6, -1)
        return torch.stack([s[0] - s[1], s[2] - s[3], s[4] - s[5]], dim=-1) / (2 * eps)

    @property
    def finest_cell_m(self) -> float:
        """Side of a finest-level grid cell in metres."""
        return float(1.0 / self.inv_extent) / self.spec.grid.finest_resolution
