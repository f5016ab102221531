"""Image metrics of rendered views: depth L1, PSNR, SSIM and (where weights exist) LPIPS.

Colour images are either uint8 (0-255) or float in [0, 1]; each argument is converted on its own,
so a float rendering can be compared with a uint8 frame. Every metric is computed in [0, 1] units.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np

from semslam.errors import SemslamError


class MetricInputError(SemslamError):
    """A metric got arrays of the wrong shape, dtype or range."""


def _unit_image(img: np.ndarray, name: str) -> np.ndarray:
    """``(H, W, 3)`` or ``(H, W)`` uint8 / float [0, 1] -> float64 in [0, 1]."""
    img = np.asarray(img)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
        raise MetricInputError(f"{name} must be (H, W, 3) or (H, W), got {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float64) / 255.0
    if not np.issubdtype(img.dtype, np.floating):
        raise MetricInputError(f"{name} must be uint8 or float in [0, 1], got dtype {img.dtype}")
    return img.astype(np.float64)


def _same_shape(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise MetricInputError(f"{what}: prediction is {a.shape} but reference is {b.shape}")


@dataclass(frozen=True)
class DepthError:
    """Absolute depth error over the valid reference pixels, in cm."""

    mean_cm: float
    median_cm: float
    pixels: int


def depth_error_cm(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> DepthError:
    """L1 error of ``pred: (H, W)`` metres against ``gt: (H, W)`` metres over pixels with ``gt > 0``
    (and ``mask: (H, W) bool`` where given). A non-finite prediction at a valid pixel raises
    ``MetricInputError`` (a broken renderer, not a large error); no valid pixel gives NaN, ``pixels == 0``."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 2:
        raise MetricInputError(f"depth must be (H, W), got {pred.shape}")
    _same_shape(pred, gt, "depth")
    valid = gt > 0
    if mask is not None:
        _same_shape(np.asarray(mask), gt, "depth mask")
        valid &= np.asarray(mask, dtype=bool)
    n = int(valid.sum())
    if n == 0:
        return DepthError(float("nan"), float("nan"), 0)
    if not np.all(np.isfinite(pred[valid])):
        raise MetricInputError("depth prediction has non-finite values at valid pixels")
    err = np.abs(pred[valid] - gt[valid]) * 100.0
    return DepthError(float(err.mean()), float(np.median(err)), n)


def depth_l1_cm(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """Mean absolute depth error in cm over pixels with ``gt > 0`` (see ``depth_error_cm``)."""
    return depth_error_cm(pred, gt, mask).mean_cm


def mse(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """Mean squared error in [0, 1] units of two images (uint8 or float in [0, 1]), over ``mask: (H, W)``."""
    p, g = _unit_image(pred, "prediction"), _unit_image(gt, "reference")
    _same_shape(p, g, "image")
    sq = (p - g) ** 2
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != p.shape[:2]:
            raise MetricInputError(f"image mask is {m.shape}, expected {p.shape[:2]}")
        sq = sq[m]
        if sq.size == 0:
            return float("nan")
    return float(sq.mean())


def psnr(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """Peak signal-to-noise ratio in dB, ``10 log10(1 / MSE)`` with images in [0, 1] (uint8 is divided
    by 255); ``inf`` for identical images."""
    m = mse(pred, gt, mask)
    return float("inf") if m == 0 else float(10.0 * np.log10(1.0 / m))


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x**2) / (2 * sigma**2))
    g /= g.sum()
    return np.outer(g, g)


def ssim(pred: np.ndarray, gt: np.ndarray, window: int = 11, sigma: float = 1.5) -> float:
    """Structural similarity (Wang et al. 2004) of two images in [0, 1] (uint8 divided by 255):
    Gaussian ``window x window`` weights with ``sigma``, K1 = 0.01, K2 = 0.03, population
    covariances, the mean SSIM over channels and over pixels at least ``window // 2`` from the border
    (matching ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1)``)."""
    p, g = _unit_image(pred, "prediction"), _unit_image(gt, "reference")
    _same_shape(p, g, "image")
    if min(p.shape[:2]) < window:
        raise MetricInputError(f"SSIM needs images of at least {window}x{window}, got {p.shape[1]}x{p.shape[0]}")
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    k = _gaussian_window(window, sigma)
    c1, c2 = 0.01**2, 0.03**2
    pad = window // 2

    def blur(x: np.ndarray) -> np.ndarray:
        # BORDER_REFLECT (edge pixel repeated) is scipy's 'reflect'; the border is cropped anyway
        return cv2.filter2D(x, cv2.CV_64F, k, borderType=cv2.BORDER_REFLECT)

    vals = []
    for ch in range(p.shape[2]):
        x, y = p[..., ch], g[..., ch]
        mx, my = blur(x), blur(y)
        vx = blur(x * x) - mx * mx
        vy = blur(y * y) - my * my
        cxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        vals.append(s[pad:-pad, pad:-pad].mean())
    return float(np.mean(vals))


# --- LPIPS ---------------------------------------------------------------------------------------
# LPIPS (Zhang et al. 2018) with AlexNet needs two weight files that cannot be downloaded here:
# torchvision's ImageNet AlexNet and the LPIPS v0.1 linear calibration layers. Both are looked for
# on the machine only; without them LPIPS is reported as unavailable (None).

_ALEXNET_FILES = ("alexnet-owt-7be5be79.pth", "alexnet-owt-4df8aa71.pth")
_LPIPS_LIN_FILES = ("alex.pth", "lpips_alex_v0.1.pth", "alex_v0.1.pth")


def _weight_dirs() -> List[Path]:
    import torch

    hub = Path(torch.hub.get_dir())
    dirs = [hub / "checkpoints", hub, hub / "lpips"]
    try:  # the lpips package ships the linear layers inside itself
        import importlib.util

        spec = importlib.util.find_spec("lpips")
        if spec is not None and spec.origin is not None:
            dirs.append(Path(spec.origin).parent / "weights" / "v0.1")
    except (ImportError, ValueError):
        pass
    return dirs


def _find_weights(search_dirs: Optional[List[Path]] = None) -> Optional[Dict[str, Path]]:
    dirs = search_dirs if search_dirs is not None else _weight_dirs()
    found: Dict[str, Path] = {}
    for d in dirs:
        for name in _ALEXNET_FILES:
            if "alexnet" not in found and (d / name).is_file():
                found["alexnet"] = d / name
        for name in _LPIPS_LIN_FILES:
            if "lin" not in found and (d / name).is_file():
                found["lin"] = d / name
    return found if len(found) == 2 else None


def lpips_available(search_dirs: Optional[List[Path]] = None) -> bool:
    """True when AlexNet and LPIPS-linear weights are already on this machine (torch hub cache,
    or the ``lpips`` package); nothing is ever downloaded."""
    return _find_weights(search_dirs) is not None


class _LpipsAlex:
    """LPIPS-Alex in plain torch: AlexNet conv features (torchvision layout) at its 5 ReLUs, unit
    normalised over channels, squared differences weighted by the learned 1x1 layers, averaged."""

    _SHIFT = (-0.030, -0.088, -0.188)
    _SCALE = (0.458, 0.448, 0.450)

    def __init__(self, alexnet_path: Path, lin_path: Path) -> None:
        import torch
        from torch import nn

        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(),
            nn.MaxPool2d(3, 2), nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(),
            nn.MaxPool2d(3, 2), nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(),
        )
        sd = torch.load(alexnet_path, map_location="cpu", weights_only=True)
        feats = {k[len("features."):]: v for k, v in sd.items() if k.startswith("features.")}
        self.features.load_state_dict(feats)
        lin = torch.load(lin_path, map_location="cpu", weights_only=True)
        # saved with dropout before each 1x1 conv (model.1), or without it (model.0)
        self.lin = []
        for i in range(5):
            key = next((k for k in (f"lin{i}.model.1.weight", f"lin{i}.model.0.weight") if k in lin), None)
            if key is None:
                raise SemslamError(f"LPIPS weights '{lin_path}' have no lin{i} layer")
            self.lin.append(lin[key].float())
        self.relu_after = {1, 4, 7, 9, 11}
        self.features.eval()

    def __call__(self, a, b) -> float:
        import torch

        shift = torch.tensor(self._SHIFT).view(1, 3, 1, 1)
        scale = torch.tensor(self._SCALE).view(1, 3, 1, 1)
        with torch.no_grad():
            xa, xb = (a * 2 - 1 - shift) / scale, (b * 2 - 1 - shift) / scale
            total = 0.0
            k = 0
            for i, layer in enumerate(self.features):
                xa, xb = layer(xa), layer(xb)
                if i in self.relu_after:
                    na = xa / (xa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                    nb = xb / (xb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                    d = torch.nn.functional.conv2d((na - nb) ** 2, self.lin[k])
                    total += float(d.mean())
                    k += 1
        return total


@functools.lru_cache(maxsize=2)
def _lpips_net(alexnet_path: str, lin_path: str) -> _LpipsAlex:
    return _LpipsAlex(Path(alexnet_path), Path(lin_path))


def lpips(pred: np.ndarray, gt: np.ndarray, search_dirs: Optional[List[Path]] = None) -> Optional[float]:
    """LPIPS-Alex distance of two ``(H, W, 3)`` images (uint8 or float [0, 1]); None when the weights
    are not on this machine (see ``lpips_available``). Lower is more similar; 0 for equal images."""
    paths = _find_weights(search_dirs)
    if paths is None:
        return None
    import torch

    p, g = _unit_image(pred, "prediction"), _unit_image(gt, "reference")
    _same_shape(p, g, "image")
    if p.ndim != 3 or p.shape[2] != 3:
        raise MetricInputError(f"LPIPS needs (H, W, 3) images, got {p.shape}")
    net = _lpips_net(str(paths["alexnet"]), str(paths["lin"]))
    to_t = lambda x: torch.from_numpy(x.astype(np.float32)).permute(2, 0, 1)[None]  # noqa: E731
    return net(to_t(p), to_t(g))


def fit_depth_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """Least-squares scale ``s = argmin sum (s pred - gt)^2 = sum(pred gt) / sum(pred^2)`` over the
    pixels where both ``pred`` and ``gt`` (any equal shapes, metres) are valid (> 0, finite): the
    one factor that takes a map of unknown scale (mapped without depth, or from monocular poses)
    to metres. NaN where no pixel is valid in both."""
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    _same_shape(p, g, "depth")
    ok = np.isfinite(p) & np.isfinite(g) & (p > 0) & (g > 0)
    den = float(np.square(p[ok]).sum())
    return float((p[ok] * g[ok]).sum() / den) if den > 0 else float("nan")


def scaled_depth_l1_cm(pred: np.ndarray, gt: np.ndarray, scale: float) -> float:
    """Mean ``|scale * pred - gt|`` in cm over the pixels with ``gt > 0`` of ``pred, gt`` (equal
    shapes, metres); a pixel where nothing was rendered (``pred = 0``) counts with its whole
    reference depth, as in ``depth_error_cm``. NaN where no pixel has ``gt > 0``."""
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    _same_shape(p, g, "depth")
    ok = g > 0
    return float(np.abs(scale * p[ok] - g[ok]).mean() * 100.0) if ok.any() else float("nan")
