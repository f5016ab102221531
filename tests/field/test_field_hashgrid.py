"""Hash encoding: layout, a float64 / python-int recomputation, gradients and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from semslam.field.hashgrid import PRIMES, HashGridEncoding, HashGridSpec


def reference_encoding(spec: HashGridSpec, table: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Direct recomputation: python-int hashing, float64 trilinear interpolation, one point at a time."""
    layout = spec.level_layout()
    out = np.zeros((x.shape[0], spec.levels, spec.features_per_level))
    offset = 0
    offsets = []
    for _, _, entries in layout:
        offsets.append(offset)
        offset += entries
    T = spec.table_size
    for n, p in enumerate(x.astype(np.float64)):
        for level, (res, dense, _) in enumerate(layout):
            pos = np.clip(p, 0.0, 1.0) * res
            lo = np.minimum(np.floor(pos), res - 1).astype(int)
            fr = pos - lo
            acc = np.zeros(spec.features_per_level)
            for bits in range(8):
                c = [int(lo[a]) + ((bits >> (2 - a)) & 1) for a in range(3)]
                if dense:
                    idx = c[0] + c[1] * (res + 1) + c[2] * (res + 1) ** 2
                else:
                    idx = ((c[0] * PRIMES[0]) ^ (c[1] * PRIMES[1]) ^ (c[2] * PRIMES[2])) % T
                w = 1.0
                for a in range(3):
                    w *= fr[a] if (bits >> (2 - a)) & 1 else 1.0 - fr[a]
                acc += w * table[offsets[level] + idx]
            out[n, level] = acc
    return out.reshape(x.shape[0], -1)


def test_layout_dense_then_hashed():
    spec = HashGridSpec(levels=16, log2_table_size=19, features_per_level=2, base_resolution=16, finest_resolution=1024)
    layout = spec.level_layout()
    res = [r for r, _, _ in layout]
    assert res[0] == 16 and res[-1] == 1024
    assert all(a < b for a, b in zip(res, res[1:]))
    dense = [d for _, d, _ in layout]
    # dense exactly where (res + 1)^3 fits the table, and those come first
    assert dense == [(r + 1) ** 3 <= 2**19 for r in res]
    assert dense.index(False) == sum(dense)
    assert spec.total_entries == sum((r + 1) ** 3 if d else 2**19 for r, d, _ in layout)
    assert spec.output_dim == 32


@pytest.mark.parametrize("features", [2, 1, 3])
def test_encoding_matches_float64_recomputation(features):
    # Finest resolution 4096 makes coordinate * prime exceed 2^32 (the int32 wrap must still be right).
    spec = HashGridSpec(
        levels=6, log2_table_size=10, features_per_level=features, base_resolution=4, finest_resolution=4096
    )
    torch.manual_seed(0)
    enc = HashGridEncoding(spec)
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)
    rng = np.random.default_rng(1)
    x = rng.random((64, 3)).astype(np.float32)
    x[0] = [0.0, 0.0, 0.0]
    x[1] = [1.0, 1.0, 1.0]
    x[2] = [1.0, 0.0, 0.5]
    x[3] = [0.999999, 0.25, 1.0]
    got = enc(torch.from_numpy(x)).detach().numpy()
    ref = reference_encoding(spec, enc.table.detach().numpy().T.astype(np.float64), x)
    assert got.shape == (64, 6 * features)
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)


def test_hash_of_large_coordinates_wraps_like_uint32():
    spec = HashGridSpec(
        levels=1, log2_table_size=12, features_per_level=2, base_resolution=8192, finest_resolution=8192
    )
    enc = HashGridEncoding(spec)
    x = torch.tensor([[0.9, 0.7, 0.95], [0.5, 0.99, 0.3]])
    idx, _ = enc.indices_and_weights(x)
    assert idx.dtype == torch.int64 and idx.shape == (1, 8, 2)
    for n in range(2):
        lo = [math.floor(float(x[n, a]) * 8192) for a in range(3)]
        expect = sorted(
            ((lo[0] + i) * PRIMES[0] ^ (lo[1] + j) * PRIMES[1] ^ (lo[2] + k) * PRIMES[2]) % 4096
            for i in (0, 1) for j in (0, 1) for k in (0, 1)
        )
        assert sorted(idx[0, :, n].tolist()) == expect


def test_weights_are_a_partition_of_unity():
    enc = HashGridEncoding(HashGridSpec(levels=4, log2_table_size=12, base_resolution=4, finest_resolution=64))
    _, w = enc.indices_and_weights(torch.rand(100, 3))
    torch.testing.assert_close(w.sum(1), torch.ones(4, 100))
    assert bool((w >= 0).all())


def test_table_gradient_matches_autograd_of_plain_gather():
    spec = HashGridSpec(levels=5, log2_table_size=9, features_per_level=2, base_resolution=4, finest_resolution=128)
    enc = HashGridEncoding(spec)
    with torch.no_grad():
        enc.table.normal_()
    x = torch.rand(300, 3)
    g_out = torch.randn(300, spec.output_dim)
    (enc(x) * g_out).sum().backward()
    custom = enc.table.grad.clone()
    # Plain autograd of the same lookup.
    table = enc.table.detach().clone().requires_grad_(True)
    idx, w = enc.indices_and_weights(x)
    feats = table.t()[idx]  # (L, 8, N, F)
    out = (feats * w[..., None]).sum(1).permute(1, 0, 2).reshape(300, -1)
    (out * g_out).sum().backward()
    torch.testing.assert_close(custom, table.grad, atol=1e-5, rtol=1e-4)


def test_point_gradient_matches_finite_differences():
    """Points that need a gradient (pose refinement) get d features / d x of the trilinear
    interpolation, checked in float64 against central differences; the table gradient is unchanged."""
    spec = HashGridSpec(levels=4, log2_table_size=10, features_per_level=2, base_resolution=4, finest_resolution=64)
    enc = HashGridEncoding(spec).double()
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)
    x = (torch.rand(40, 3, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    assert torch.autograd.gradcheck(enc, (x,), eps=1e-6, atol=1e-5)
    g_out = torch.randn(40, spec.output_dim, dtype=torch.float64)
    (enc(x) * g_out).sum().backward()
    with_points = enc.table.grad.clone()
    enc.table.grad = None
    (enc(x.detach()) * g_out).sum().backward()
    torch.testing.assert_close(with_points, enc.table.grad)


def test_encoding_input_checks():
    enc = HashGridEncoding(HashGridSpec(levels=2, log2_table_size=8, base_resolution=2, finest_resolution=8))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        enc(torch.rand(10, 2))
    with pytest.raises(TypeError, match="floating-point"):
        enc(torch.zeros(10, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="on meta"):
        enc(torch.rand(10, 3, device="meta"))
    with pytest.raises(ValueError, match="resolutions"):
        HashGridSpec(base_resolution=64, finest_resolution=32)
