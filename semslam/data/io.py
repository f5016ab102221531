"""Image reading with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from semslam.errors import DatasetError


def read_rgb(path: Path) -> np.ndarray:
    """A colour image as ``(H, W, 3) uint8`` RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot read image '{path}'" + ("" if Path(path).exists() else " (missing)"))
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_png16(path: Path) -> np.ndarray:
    """A single-channel PNG as stored (uint16 or uint8), ``(H, W)``."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot read image '{path}'" + ("" if Path(path).exists() else " (missing)"))
    if img.ndim == 3:
        img = img[..., 0]
    return img


def read_depth(path: Path, scale: float, invalid_raw: int | None = None) -> np.ndarray:
    """A depth PNG as ``(H, W) float32`` metres: ``raw / scale``; ``invalid_raw`` and 0 become 0."""
    raw = read_png16(path)
    depth = raw.astype(np.float32) / np.float32(scale)
    if invalid_raw is not None:
        depth[raw == invalid_raw] = 0.0
    return depth


def read_labels(path: Path) -> np.ndarray:
    """A label PNG (8 or 16 bit) as ``(H, W) int32`` ids."""
    return read_png16(path).astype(np.int32)


def write_labels(path: Path, labels: np.ndarray) -> None:
    """Write ``labels: (H, W)`` int ids as a 16-bit PNG (8-bit when all ids < 256)."""
    labels = np.asarray(labels)
    if labels.min(initial=0) < 0 or labels.max(initial=0) > 65535:
        raise ValueError("label ids must be in [0, 65535]")
    arr = labels.astype(np.uint8 if labels.max(initial=0) < 256 else np.uint16)
    if not cv2.imwrite(str(path), arr):
        raise DatasetError(f"cannot write '{path}'")


def write_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    """Write ``depth: (H, W)`` metres as a 16-bit PNG of ``round(depth * scale)``."""
    raw = np.clip(np.round(depth.astype(np.float64) * scale), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), raw):
        raise DatasetError(f"cannot write '{path}'")


def write_rgb(path: Path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write ``rgb: (H, W, 3) uint8`` RGB as JPEG or PNG (by extension)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if str(path).lower().endswith((".jpg", ".jpeg")) else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise DatasetError(f"cannot write '{path}'")
