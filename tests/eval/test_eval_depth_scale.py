"""The least-squares depth scale of a map learnt without depth, and the held-out block that uses it."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.eval.heldout import HeldoutFrame, evaluate_heldout
from semslam.eval.image import MetricInputError, fit_depth_scale, scaled_depth_l1_cm
from semslam.geometry import Intrinsics

INTR = Intrinsics(fx=50.0, fy=50.0, cx=19.5, cy=14.5, width=40, height=30)


def test_fit_depth_scale_recovers_a_known_scale():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 4.0, (30, 40)).astype(np.float32)
    pred = gt / 2.5
    gt[:2] = 0.0  # invalid reference pixels
    pred[5, :10] = 0.0  # nothing rendered there
    pred[6, :3] = np.nan
    assert fit_depth_scale(pred, gt) == pytest.approx(2.5, rel=1e-6)
    assert scaled_depth_l1_cm(np.nan_to_num(pred), gt, 2.5) == pytest.approx(
        100.0 * gt[5, :10].sum() / (gt > 0).sum() + 100.0 * gt[6, :3].sum() / (gt > 0).sum(), rel=1e-5)
    # noise around the scaled depth: the fit stays close, the least-squares optimum (no better factor)
    noisy = gt / 0.8 + rng.normal(0.0, 0.02, gt.shape).astype(np.float32)
    noisy[gt == 0] = 0.0
    s = fit_depth_scale(noisy, gt)
    assert s == pytest.approx(0.8, rel=0.01)
    ok = gt > 0
    sse = lambda k: float(((k * noisy[ok] - gt[ok]) ** 2).sum())  # noqa: E731
    assert sse(s) <= min(sse(s * 0.99), sse(s * 1.01))
    assert np.isnan(fit_depth_scale(np.zeros((3, 3)), np.ones((3, 3))))
    assert np.isnan(scaled_depth_l1_cm(np.ones((3, 3)), np.zeros((3, 3)), 1.0))
    with pytest.raises(MetricInputError):
        fit_depth_scale(np.ones((3, 3)), np.ones((3, 4)))


def _frame(index, depth):
    return HeldoutFrame(index=index, map_id=0, T_world_cam=np.eye(4),
                        rgb=np.full((INTR.height, INTR.width, 3), 128, np.uint8), depth=depth)


def _render(depth):
    h, w = INTR.height, INTR.width
    return {"rgb": np.full((h, w, 3), 0.5, np.float32), "depth": depth.astype(np.float32),
            "acc": np.ones((h, w), np.float32)}


def test_heldout_block_aligns_depth_by_one_scale_over_all_frames():
    """Two frames rendered at 0.4x their depth: one scale (2.5) fits both exactly; unaligned the
    error is 60 % of the depth. Without alignment the block says so and has no scale."""
    h, w = INTR.height, INTR.width
    gts = [np.full((h, w), 2.0, np.float32), np.linspace(1.0, 3.0, h * w, dtype=np.float32).reshape(h, w)]
    frames = [_frame(i, g) for i, g in enumerate(gts)]
    renders = {i: _render(0.4 * g) for i, g in enumerate(gts)}
    fn = lambda fr: [lambda T, intr: renders[fr.index]]  # noqa: E731
    block = evaluate_heldout(frames, fn, INTR, depth_align="scale")
    assert block["depth_aligned"] == "scale"
    assert block["depth_scale"] == pytest.approx(2.5, rel=1e-5)
    assert block["depth_l1_cm"] == pytest.approx(0.0, abs=1e-3)
    assert block["depth_l1_unaligned_cm"] == pytest.approx(0.6 * 200.0, rel=1e-4)  # both frames average 2 m
    plain = evaluate_heldout(frames, fn, INTR)
    assert plain["depth_aligned"] == "none" and "depth_scale" not in plain
    assert plain["depth_l1_cm"] == pytest.approx(block["depth_l1_unaligned_cm"], rel=1e-6)
    with pytest.raises(ValueError, match="depth_align"):
        evaluate_heldout(frames, fn, INTR, depth_align="median")
