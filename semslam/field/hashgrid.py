"""Multiresolution hash encoding (Instant-NGP) in pure PyTorch.

All levels share one concatenated, feature-planar table ``(F, total_entries)``. Coarse levels whose dense grid of
``(res + 1)^3`` vertices fits in ``2^log2_table_size`` entries are indexed densely; the others use
the Instant-NGP spatial hash ``(x * 1) xor (y * 2654435761) xor (z * 805459861) mod T``.

Speed: PyTorch's own backward of a large gather is slow on CPU (it dominated a training step), so
the lookup is a custom ``autograd.Function`` whose backward scatter-adds the weighted output
gradient into the table with ``index_add_``. Points that require a gradient (a keyframe pose being
refined) get one through differentiable trilinear weights: the backward then also returns the
weights' gradient (the corner features), which costs more; other points get their weights without
autograd. Normals and eikonal terms use finite differences of the SDF either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Tuple

import torch
from torch import nn

from semslam.geometry.shapes import check_shape

#: Instant-NGP hash primes for x, y, z.
PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class HashGridSpec:
    """Sizes of a hash encoding.

    ``levels`` L, ``log2_table_size`` (T = 2^log2 entries per hashed level), ``features_per_level``
    F, ``base_resolution`` and ``finest_resolution`` (cells per unit-cube side at the coarsest and
    finest level; the levels grow geometrically in between).
    """

    levels: int = 16
    log2_table_size: int = 19
    features_per_level: int = 2
    base_resolution: int = 16
    finest_resolution: int = 1024

    def __post_init__(self) -> None:
        if self.levels < 1:
            raise ValueError(f"hash grid levels must be >= 1, got {self.levels}")
        if not 4 <= self.log2_table_size <= 30:
            raise ValueError(f"hash grid log2_table_size must be in [4, 30], got {self.log2_table_size}")
        if self.features_per_level < 1:
            raise ValueError(f"hash grid features_per_level must be >= 1, got {self.features_per_level}")
        if not 1 <= self.base_resolution <= self.finest_resolution:
            raise ValueError(
                f"hash grid resolutions need 1 <= base ({self.base_resolution}) <= finest ({self.finest_resolution})"
            )

    @property
    def table_size(self) -> int:
        return 1 << self.log2_table_size

    def resolutions(self) -> List[int]:
        """Cells per side of each level, coarse to fine."""
        if self.levels == 1:
            return [self.base_resolution]
        b = math.exp((math.log(self.finest_resolution) - math.log(self.base_resolution)) / (self.levels - 1))
        # The tiny epsilon keeps exact powers (e.g. 16 * 2^k) from flooring one below.
        return [int(math.floor(self.base_resolution * b**level + 1e-6)) for level in range(self.levels)]

    def level_layout(self) -> List[Tuple[int, bool, int]]:
        """Per level ``(resolution, dense, entries)``; dense levels hold ``(res + 1)^3`` entries."""
        out = []
        for res in self.resolutions():
            dense_entries = (res + 1) ** 3
            if dense_entries <= self.table_size:
                out.append((res, True, dense_entries))
            else:
                out.append((res, False, self.table_size))
        return out

    @property
    def total_entries(self) -> int:
        return sum(e for _, _, e in self.level_layout())

    @property
    def output_dim(self) -> int:
        return self.levels * self.features_per_level


def corner_indices_and_weights(
    x: torch.Tensor, res: torch.Tensor, strides: torch.Tensor, n_dense: int, mask: int, offsets: torch.Tensor
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Table rows ``(L, 8, N) int64`` and trilinear weights ``(L, 8, N)`` of ``x: (N, 3)`` in [0, 1].

    ``res: (L,)`` float cells per side; ``strides: (L, 3) int64`` (dense levels: 1, r+1, (r+1)^2;
    hashed levels: the primes); the first ``n_dense`` levels are dense; ``offsets: (L,) int32``
    first row of each level in the concatenated table. Level-major layout keeps every elementwise
    op contiguous, which is several times faster on CPU than broadcasting over a trailing corner axis.
    """
    f = "corner_indices_and_weights"
    dims = check_shape(f, "x", x, ("N", 3))
    check_shape(f, "res", res, ("L",), dims)
    check_shape(f, "strides", strides, ("L", 3), dims)
    check_shape(f, "offsets", offsets, ("L",), dims)
    n, n_levels = x.shape[0], res.shape[0]
    pos = x.t().contiguous()[None] * res[:, None, None]  # (L, 3, N)
    # Clamp the lower corner so x == 1 interpolates inside the last cell instead of past it.
    lo = torch.minimum(pos.floor(), (res - 1)[:, None, None]).clamp_min_(0)
    frac = pos - lo
    lo_i = lo.to(torch.int64) * strides[:, :, None]  # coordinate * stride, (L, 3, N)
    hi_i = lo_i + strides[:, :, None]  # (coordinate + 1) * stride
    if n_dense < n_levels:
        # Only the low log2(T) bits survive "mod T" and xor acts bitwise, so masking each product
        # first is exact; what remains fits int32.
        lo_i[n_dense:] &= mask
        hi_i[n_dense:] &= mask
    lo_i = lo_i.to(torch.int32)
    hi_i = hi_i.to(torch.int32)
    idx = torch.empty(n_levels, 8, n, dtype=torch.int32, device=x.device)
    w = torch.empty(n_levels, 8, n, dtype=x.dtype, device=x.device)
    axes = [(lo_i[:, a], hi_i[:, a]) for a in range(3)]
    weights = [(1.0 - frac[:, a], frac[:, a]) for a in range(3)]
    d = n_dense
    c = 0
    for i in range(2):
        for j in range(2):
            wxy = weights[0][i] * weights[1][j]
            for k in range(2):
                if d > 0:
                    torch.add(axes[0][i][:d], axes[1][j][:d], out=idx[:d, c])
                    idx[:d, c] += axes[2][k][:d]
                if d < n_levels:
                    torch.bitwise_xor(axes[0][i][d:], axes[1][j][d:], out=idx[d:, c])
                    idx[d:, c] ^= axes[2][k][d:]
                torch.mul(wxy, weights[2][k], out=w[:, c])
                c += 1
    idx += offsets[:, None, None]
    return idx.to(torch.int64), w


class _HashLookup(torch.autograd.Function):
    """``out[f, l, n] = sum_c w[l, c, n] * table[f, idx[l, c, n]]`` with a scatter-add backward.

    The table is stored feature-planar ``(F, total_entries)``: each feature is gathered and
    accumulated as a contiguous ``(L, N)`` plane, which is about twice as fast on CPU as
    interleaved ``(..., F)`` rows with a broadcast weight.
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        n_levels, _, n = idx.shape
        flat = idx.reshape(-1)
        out = torch.empty(table.shape[0], n_levels, n, dtype=table.dtype, device=table.device)
        for f in range(table.shape[0]):
            feats = table[f].index_select(0, flat).view(n_levels, 8, n)
            o = out[f]
            torch.mul(feats[:, 0], w[:, 0], out=o)
            for c in range(1, 8):
                o.addcmul_(feats[:, c], w[:, c])
        ctx.save_for_backward(flat, w, table)
        ctx.table_shape = table.shape
        return out  # (F, L, N)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        flat, w, table = ctx.saved_tensors
        grad_table = grad_w = None
        # The incoming gradient is a permuted view of the MLP input's gradient: make each
        # feature plane contiguous once, or every product below strides through memory.
        grad_out = grad_out.contiguous()
        if ctx.needs_input_grad[0]:
            grad_table = torch.zeros(ctx.table_shape, dtype=grad_out.dtype, device=grad_out.device)
            for f in range(ctx.table_shape[0]):
                g = (grad_out[f][:, None, :] * w).reshape(-1)  # (L * 8 * N,)
                grad_table[f].index_add_(0, flat, g)
        if ctx.needs_input_grad[2]:
            # d out / d w[l, c, n] = table[f, idx[l, c, n]] (only when the points need a gradient)
            grad_w = torch.zeros_like(w)
            for f in range(ctx.table_shape[0]):
                feats = table[f].index_select(0, flat).view(w.shape)
                grad_w.addcmul_(feats, grad_out[f][:, None, :])
        return grad_table, None, grad_w


class HashGridEncoding(nn.Module):
    """Encode points ``x: (N, 3)`` in the unit cube [0, 1]^3 into ``(N, L * F)`` features.

    Points outside the cube are clamped onto it. The table is initialised uniformly in
    [-1e-4, 1e-4] as in Instant-NGP.
    """

    def __init__(self, spec: HashGridSpec) -> None:
        super().__init__()
        self.spec = spec
        layout = spec.level_layout()
        # Feature-planar (F, total_entries): see _HashLookup.
        self.table = nn.Parameter(torch.empty(spec.features_per_level, spec.total_entries).uniform_(-1e-4, 1e-4))
        offsets, o = [], 0
        for _, _, entries in layout:
            offsets.append(o)
            o += entries
        # Dense levels come first (resolutions grow), so each kind is a contiguous slice of levels.
        self.n_dense = sum(1 for _, d, _ in layout if d)
        res = torch.tensor([r for r, _, _ in layout], dtype=torch.float32)
        strides = torch.tensor(
            [[1, r + 1, (r + 1) ** 2] if d else list(PRIMES) for r, d, _ in layout], dtype=torch.int64
        )
        self.register_buffer("res", res, persistent=False)
        self.register_buffer("strides", strides, persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.int32), persistent=False)
        self.mask = spec.table_size - 1

    @property
    def output_dim(self) -> int:
        return self.spec.output_dim

    def indices_and_weights(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Table rows ``(L, 8, N) int64`` and trilinear weights ``(L, 8, N)`` of ``x: (N, 3)``."""
        return corner_indices_and_weights(
            x.clamp(0.0, 1.0), self.res, self.strides, self.n_dense, self.mask, self.offsets
        )

    def trilinear_weights(self, x: torch.Tensor) -> torch.Tensor:
        """The weights of ``indices_and_weights`` ``(L, 8, N)`` as a differentiable function of ``x: (N, 3)``."""
        check_shape("HashGridEncoding.trilinear_weights", "x", x, ("N", 3))
        pos = x.clamp(0.0, 1.0).t()[None] * self.res[:, None, None]  # (L, 3, N)
        lo = torch.minimum(pos.detach().floor(), (self.res - 1)[:, None, None]).clamp_min(0)
        frac = pos - lo
        ws = [(1.0 - frac[:, a], frac[:, a]) for a in range(3)]
        # corner order of corner_indices_and_weights: x outermost, z innermost
        return torch.stack([ws[0][i] * ws[1][j] * ws[2][k] for i in range(2) for j in range(2) for k in range(2)], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Features ``(N, L * F)`` (level-major: level 0's F features first) of ``x: (N, 3)``."""
        check_shape("HashGridEncoding.forward", "x", x, ("N", 3))
        if not x.is_floating_point():
            raise TypeError(f"hash encoding expects floating-point points, got {x.dtype}")
        if x.device != self.table.device:
            raise ValueError(f"points are on {x.device} but the hash table is on {self.table.device}")
        with torch.no_grad():
            idx, w = self.indices_and_weights(x.detach().to(self.table.dtype))
        if x.requires_grad and torch.is_grad_enabled():
            # points that need a gradient (a keyframe pose being refined): differentiable weights
            w = self.trilinear_weights(x.to(self.table.dtype))
        out = _HashLookup.apply(self.table, idx, w)  # (F, L, N)
        return out.permute(2, 1, 0).reshape(x.shape[0], -1)
