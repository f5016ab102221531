"""Image metrics on hand-made cases."""

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from semslam.eval.image import (
    MetricInputError,
    depth_error_cm,
    depth_l1_cm,
    lpips,
    lpips_available,
    psnr,
    ssim,
)


def _img(seed=0, shape=(48, 64, 3)) -> np.ndarray:
    return np.random.default_rng(seed).random(shape)


def test_depth_l1_over_valid_pixels_only():
    gt = np.full((4, 5), 2.0, np.float32)
    gt[0, :] = 0.0  # invalid: ignored even though the prediction is far off there
    pred = gt + 0.01
    pred[0, :] = 9.0
    pred[3, 4] = 2.5  # one 50 cm error among 15 valid pixels
    e = depth_error_cm(pred, gt)
    assert e.pixels == 15
    assert e.mean_cm == pytest.approx((14 * 1.0 + 50.0) / 15, rel=1e-5)
    assert e.median_cm == pytest.approx(1.0, rel=1e-4)
    assert depth_l1_cm(pred, gt) == pytest.approx(e.mean_cm)
    mask = np.ones_like(gt, bool)
    mask[3, 4] = False
    assert depth_l1_cm(pred, gt, mask) == pytest.approx(1.0, rel=1e-4)
    assert depth_error_cm(pred, np.zeros_like(gt)).pixels == 0


def test_depth_errors():
    with pytest.raises(MetricInputError, match="prediction is"):
        depth_l1_cm(np.zeros((3, 4)), np.zeros((4, 3)))
    with pytest.raises(MetricInputError, match=r"\(H, W\)"):
        depth_l1_cm(np.zeros((3, 4, 1)), np.zeros((3, 4, 1)))
    bad = np.ones((2, 2))
    bad[0, 0] = np.nan
    with pytest.raises(MetricInputError, match="non-finite"):
        depth_l1_cm(bad, np.ones((2, 2)))


def test_psnr_of_known_mse():
    gt = np.full((10, 10, 3), 0.5)
    pred = gt + 0.1  # MSE = 0.01 -> 20 dB
    assert psnr(pred, gt) == pytest.approx(20.0, abs=1e-9)
    assert psnr(gt, gt) == float("inf")
    # uint8 and float agree: 10 grey levels off everywhere
    g8 = np.full((8, 8, 3), 100, np.uint8)
    p8 = g8 + np.uint8(10)
    expected = 10 * np.log10(1.0 / (10 / 255.0) ** 2)
    assert psnr(p8, g8) == pytest.approx(expected)
    assert psnr(p8.astype(np.float32) / 255.0, g8) == pytest.approx(expected, rel=1e-6)
    mask = np.zeros((10, 10), bool)
    mask[:5] = True
    pred2 = gt.copy()
    pred2[:5] += 0.1
    pred2[5:] += 0.3
    assert psnr(pred2, gt, mask) == pytest.approx(20.0, abs=1e-9)


def test_ssim_equal_images_and_against_skimage():
    a = _img(0)
    assert ssim(a, a) == pytest.approx(1.0)
    b = np.clip(a * 0.8 + 0.1 * _img(1), 0, 1)
    ref = structural_similarity(
        a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1
    )
    assert ssim(a, b) == pytest.approx(ref, abs=1e-6)
    assert ssim(a, b) < 0.99
    a8, b8 = (a * 255).astype(np.uint8), (b * 255).astype(np.uint8)
    ref8 = structural_similarity(
        a8.astype(np.float64) / 255, b8.astype(np.float64) / 255, gaussian_weights=True, sigma=1.5,
        use_sample_covariance=False, data_range=1.0, channel_axis=-1,
    )
    assert ssim(a8, b8) == pytest.approx(ref8, abs=1e-6)


def test_image_metric_errors():
    with pytest.raises(MetricInputError, match="prediction is"):
        psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)))
    with pytest.raises(MetricInputError, match="uint8 or float"):
        psnr(np.zeros((4, 4, 3), np.int64), np.zeros((4, 4, 3), np.int64))
    with pytest.raises(MetricInputError, match="at least 11x11"):
        ssim(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))


def test_lpips_unavailable_without_weights(tmp_path):
    assert lpips_available([tmp_path]) is False
    assert lpips(_img(0), _img(1), search_dirs=[tmp_path]) is None


def test_lpips_with_weights_on_disk(tmp_path):
    torch = pytest.importorskip("torch")
    from torch import nn

    # random stand-ins with the real files' names and layouts: checks loading and the formula's
    # zero for equal images, not the calibrated values
    torch.manual_seed(0)
    feats = nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2), nn.Conv2d(64, 192, 5, padding=2),
        nn.ReLU(), nn.MaxPool2d(3, 2), nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(),
    )
    torch.save({f"features.{k}": v for k, v in feats.state_dict().items()}, tmp_path / "alexnet-owt-7be5be79.pth")
    chans = [64, 192, 384, 256, 256]
    torch.save({f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate(chans)}, tmp_path / "alex.pth")
    assert lpips_available([tmp_path])
    a, b = _img(0, (64, 64, 3)), _img(1, (64, 64, 3))
    assert lpips(a, a, search_dirs=[tmp_path]) == pytest.approx(0.0, abs=1e-6)
    assert lpips(a, b, search_dirs=[tmp_path]) > 0.0


def test_ssim_and_psnr_on_real_frames(redkitchen_dir):
    from semslam.data.io import read_rgb

    a = read_rgb(redkitchen_dir / "frame-000000.color.jpg")
    b = read_rgb(redkitchen_dir / "frame-000001.color.jpg")
    assert a.shape == (480, 640, 3)
    ref = structural_similarity(
        a.astype(np.float64) / 255, b.astype(np.float64) / 255, gaussian_weights=True, sigma=1.5,
        use_sample_covariance=False, data_range=1.0, channel_axis=-1,
    )
    assert ssim(a, b) == pytest.approx(ref, abs=1e-6)
    assert 0.0 < ssim(a, b) < 1.0
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2) / 255.0**2
    assert psnr(a, b) == pytest.approx(10 * np.log10(1 / mse))
