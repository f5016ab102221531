#!/usr/bin/env python
"""Train a DBoW2 ORB vocabulary for ORB-SLAM3.

  python tools/train_vocab.py --images DIR_OR_GLOB... --output voc.txt[.gz] [--k 10 --levels 5]
  python tools/train_vocab.py --dataset synthetic/room0 --dataset synthetic/apartment --stride 5 --output ...
  python tools/train_vocab.py --procedural 300 --output ...   # images with random procedural textures

Sources can be combined. ORB descriptors come from cv2.ORB (ORB-SLAM's pyramid: 8 levels, x1.2).
"""

from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path
from typing import Iterator, List, Optional

import numpy as np

from semslam.errors import SemslamError
from semslam.tracking.vocab import images_descriptors, train_vocabulary

IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff"}


def image_paths(specs: List[str]) -> List[Path]:
    """Image files named by folders (searched recursively) or glob patterns."""
    out: List[Path] = []
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in IMAGE_EXT and "depth" not in q.name)
        else:
            hits = sorted(Path(h) for h in glob.glob(spec, recursive=True))
            if not hits:
                raise SemslamError(f"--images '{spec}' matches no file")
            out += [h for h in hits if h.suffix.lower() in IMAGE_EXT]
    return out


def read_images(paths: List[Path]) -> Iterator[np.ndarray]:
    import cv2

    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SemslamError(f"cannot read image '{p}'")
        yield img


def dataset_images(spec: str, stride: int, fmt: Optional[str] = None) -> Iterator[np.ndarray]:
    from semslam.data.registry import open_dataset

    seq = open_dataset(spec, format=fmt, stride=stride)
    for frame in seq:
        yield frame.rgb


def procedural_images(n: int, seed: int, width: int = 640, height: int = 480) -> Iterator[np.ndarray]:
    """Gray images of random procedural textures: multi-scale noise, shapes, stripes, checkers,
    glyphs, seen under random perspective warps and blur (a stand-in for textured indoor surfaces)."""
    import cv2

    rng = np.random.default_rng(seed)
    for _ in range(n):
        img = np.zeros((height, width), np.float32)
        for octave in range(rng.integers(1, 4)):
            s = int(rng.integers(4, 64))
            small = rng.random((height // s + 2, width // s + 2)).astype(np.float32)
            img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)[:height, :width] * rng.uniform(
                20, 90
            )
        img = (img - img.min()) / max(1e-6, img.max() - img.min()) * 255
        canvas = img.astype(np.uint8)
        for _ in range(int(rng.integers(10, 60))):
            c = int(rng.integers(0, 256))
            kind = rng.integers(0, 5)
            x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
            if kind == 0:
                cv2.rectangle(canvas, (x, y), (x + int(rng.integers(5, 120)), y + int(rng.integers(5, 120))), c, -1)
            elif kind == 1:
                cv2.circle(canvas, (x, y), int(rng.integers(3, 60)), c, int(rng.choice([-1, 2, 4])))
            elif kind == 2:
                cv2.line(
                    canvas,
                    (x, y),
                    (int(rng.integers(0, width)), int(rng.integers(0, height))),
                    c,
                    int(rng.integers(1, 6)),
                )
            elif kind == 3:
                txt = "".join(chr(int(rng.integers(33, 127))) for _ in range(int(rng.integers(2, 8))))
                cv2.putText(
                    canvas, txt, (x, y), int(rng.integers(0, 8)), rng.uniform(0.5, 2.5), c, int(rng.integers(1, 4))
                )
            else:
                period = int(rng.integers(4, 30))
                w, h = int(rng.integers(30, 200)), int(rng.integers(30, 200))
                yy, xx = np.mgrid[0:h, 0:w]
                patch = (((xx // period) + (yy // period)) % 2 if rng.random() < 0.5 else (xx // period) % 2) * c
                y2, x2 = min(height, y + h), min(width, x + w)
                canvas[y:y2, x:x2] = patch[: y2 - y, : x2 - x].astype(np.uint8)
        # a random homography: textures seen at slant, as on walls and floors
        src = np.float32([[0, 0], [width, 0], [width, height], [0, height]])
        dst = (src + rng.uniform(-0.15, 0.15, (4, 2)) * [width, height]).astype(np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        canvas = cv2.warpPerspective(canvas, H, (width, height), borderMode=cv2.BORDER_REFLECT)
        if rng.random() < 0.5:
            canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.5, 1.5))
        yield canvas


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", nargs="+", default=[], help="image folders or glob patterns")
    ap.add_argument("--dataset", action="append", default=[], help="a dataset spec for open_dataset (repeatable)")
    ap.add_argument("--format", default=None, help="loader of --dataset folders (e.g. synthetic)")
    ap.add_argument("--stride", type=int, default=5, help="frame stride for --dataset")
    ap.add_argument("--procedural", type=int, default=0, help="number of procedural texture images to add")
    ap.add_argument("--output", required=True, help="voc.txt or voc.txt.gz")
    ap.add_argument("--k", type=int, default=10, help="branching factor")
    ap.add_argument("--levels", type=int, default=5, help="depth of the tree")
    ap.add_argument("--features", type=int, default=1000, help="ORB features per image")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        descs: List[np.ndarray] = []
        t0 = time.time()
        if args.images:
            paths = image_paths(args.images)
            if not paths:
                raise SemslamError("--images: no image files found")
            descs += images_descriptors(read_images(paths), args.features)
        for spec in args.dataset:
            descs += images_descriptors(dataset_images(spec, args.stride, args.format), args.features)
        if args.procedural:
            descs += images_descriptors(procedural_images(args.procedural, args.seed), args.features)
        if not descs:
            raise SemslamError("no training images: give --images, --dataset or --procedural")
        n = sum(len(d) for d in descs)
        print(f"{len(descs)} images, {n} descriptors ({time.time() - t0:.1f} s)", file=sys.stderr)
        voc = train_vocabulary(descs, k=args.k, levels=args.levels, seed=args.seed)
        out = voc.save(args.output)
        print(
            f"wrote {out}: k={voc.k} L={voc.levels}, {len(voc.parents) - 1} nodes, {voc.num_words} words, "
            f"{out.stat().st_size / 1e6:.2f} MB ({time.time() - t0:.1f} s)",
            file=sys.stderr,
        )
    except SemslamError as exc:
        print(f"train_vocab: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # (the synthetic generator may spawn workers: keep the guard)
    sys.exit(main())
