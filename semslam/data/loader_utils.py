"""Helpers every dataset loader shares: typed options, folders, image pairs and size checks, matrix files,
numbered files."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple, Type, TypeVar

import numpy as np

from semslam.config.typed import from_dict
from semslam.data.io import read_depth, read_png16, read_rgb
from semslam.errors import ConfigError, DatasetError
from semslam.geometry import Intrinsics

OptionsT = TypeVar("OptionsT")


def parse_options(cls: Type[OptionsT], fmt: str, options: Mapping[str, Any]) -> OptionsT:
    """``options`` (``dataset.options``) as loader ``fmt``'s options dataclass ``cls``, through the
    config's ``from_dict``: ``DatasetError`` naming an unknown key or a value of the wrong type."""
    try:
        return from_dict(cls, dict(options), prefix="dataset.options")
    except ConfigError as e:
        raise DatasetError(f"dataset format '{fmt}': {e}") from None


def dataset_folder(folder: Path) -> Path:
    """``folder`` as a ``Path``; ``DatasetError`` when it is not an existing folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"dataset folder '{folder}' does not exist")
    return folder


def check_frame_sizes(rgb: np.ndarray, depth: np.ndarray, rgb_path: Path, depth_path: Path, intr: Intrinsics) -> None:
    """Raise ``DatasetError`` naming both files when colour and depth differ in size, or depth
    and the intrinsics do."""
    if rgb.shape[:2] != depth.shape:
        raise DatasetError(
            f"colour '{rgb_path}' is {rgb.shape[1]}x{rgb.shape[0]} but depth '{depth_path}' is "
            f"{depth.shape[1]}x{depth.shape[0]}"
        )
    if depth.shape != (intr.height, intr.width):
        raise DatasetError(
            f"depth '{depth_path}' is {depth.shape[1]}x{depth.shape[0]} but the intrinsics say "
            f"{intr.width}x{intr.height}"
        )


def read_rgbd(
    rgb_path: Path, depth_path: Path, depth_scale: float, intr: Intrinsics, invalid_raw: Optional[int] = None
) -> Tuple[np.ndarray, np.ndarray]:
    """``(rgb: (H, W, 3) uint8, depth: (H, W) float32 metres)`` of one frame's two files (depth = raw /
    ``depth_scale``, ``invalid_raw`` and 0 read as 0), checked against each other and ``intr`` by
    ``check_frame_sizes``."""
    rgb = read_rgb(rgb_path)
    depth = read_depth(depth_path, depth_scale, invalid_raw=invalid_raw)
    check_frame_sizes(rgb, depth, rgb_path, depth_path, intr)
    return rgb, depth


def read_matrix_txt(path: Path, shape: Tuple[int, int]) -> np.ndarray:
    """A whitespace-separated numeric matrix file as ``shape`` float64 (may hold inf/nan).

    Raises ``DatasetError`` naming the file (and line) when it is missing, unreadable, or not
    ``shape`` numbers.
    """
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise DatasetError(f"pose/matrix file '{path}' is missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read '{path}': {e.__class__.__name__}") from None
    rows = [(n, line.replace(",", " ").split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if len(rows) != shape[0]:
        raise DatasetError(f"'{path}' has {len(rows)} rows, expected a {shape[0]}x{shape[1]} matrix")
    out = np.empty(shape, dtype=np.float64)
    for r, (lineno, fields) in enumerate(rows):
        if len(fields) != shape[1]:
            raise DatasetError(f"{path}:{lineno}: expected {shape[1]} numbers, got {len(fields)}")
        for c, f in enumerate(fields):
            try:
                out[r, c] = float(f)
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: '{f}' is not a number") from None
    return out


def numbered_files(folder: Path, suffixes: Iterable[str], prefix: str = "") -> Dict[int, Path]:
    """``{N: path}`` of the files ``<prefix><N><suffix>`` in ``folder`` (N a non-negative integer;
    prefix and suffixes matched case-insensitively). Two files of one number (``5.jpg`` and
    ``5.png``, ``frame5.jpg`` and ``frame005.jpg``) are a ``DatasetError`` naming both."""
    out: Dict[int, Path] = {}
    suffixes = tuple(s.lower() for s in suffixes)
    prefix = prefix.lower()
    for p in sorted(folder.iterdir()):
        name = p.name.lower()
        suf = next((s for s in suffixes if name.endswith(s)), None)
        if suf is None or not name.startswith(prefix):
            continue
        stem = name[len(prefix): -len(suf)]
        if not (stem.isascii() and stem.isdigit()):
            continue
        n = int(stem)
        if n in out:
            raise DatasetError(f"two files for frame {n}: '{out[n]}' and '{p}'")
        out[n] = p
    return out


def intrinsics_override(intr: Intrinsics, override: Optional[Mapping[str, Any]], what: str) -> Intrinsics:
    """``intr`` with the keys of ``override`` (``fx, fy, cx, cy, width, height, distortion``) replaced."""
    if not override:
        return intr
    unknown = set(override) - {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    if unknown:
        raise DatasetError(f"{what}: unknown intrinsics keys {sorted(unknown)}")
    d = intr.to_dict()
    d.update(override)
    return Intrinsics.from_dict(d)


def image_size(path: Path) -> Tuple[int, int]:
    """``(width, height)`` of an image file (reads it)."""
    img = read_png16(path)
    return int(img.shape[1]), int(img.shape[0])
