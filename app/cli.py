"""``semslam-app``: the command line of the application.

Parses options, resolves the config (the one validation point), makes the run folder, and hands
over to the pipeline. Every user error ends as one line ``semslam-app: error: ...`` on stderr with
exit status 2; nothing is printed as a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

from semslam.errors import SemslamError

PROG = "semslam-app"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Dense semantic RGB-D SLAM: tracking + neural implicit semantic mapping.",
    )
    p.add_argument("--dataset", default=None, help="name/scene (e.g. synthetic/room0, replica/room0) or a dataset folder (default: synthetic/room0)")
    p.add_argument("--format", default=None, help="loader for a dataset folder: synthetic, replica, tum, scannet, 7scenes, azure")
    p.add_argument("--config", default=None, help="config YAML (a path or a name under configs/); default: configs/<dataset>.yaml or configs/base.yaml")
    p.add_argument("--data-root", default=None, help="root folder of named datasets (default: $SEMSLAM_DATA, then ./data)")
    p.add_argument("--output", default=None, help="run folder (default: runs/<dataset>-<time>)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None, help="compute device for mapping (default from config: auto)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a config value (repeatable)")
    return p


def _cli_extra(args: argparse.Namespace) -> dict:
    """The options that map onto config keys, as a nested dict (applied before --set)."""
    extra: dict = {}
    ds = {}
    if args.dataset is not None:
        ds["spec"] = args.dataset
    if args.format is not None:
        ds["format"] = args.format
    if args.data_root is not None:
        ds["root"] = args.data_root
    if args.max_frames is not None:
        ds["max_frames"] = args.max_frames
    if ds:
        extra["dataset"] = ds
    if args.device is not None:
        extra["device"] = args.device
    return extra


def resolve(args: argparse.Namespace):
    """Config from the options: ``--config`` (or the dataset's default config), CLI options, ``--set``."""
    from semslam.config import load_config
    from semslam.config.loader import default_config_for

    config_path = args.config or default_config_for(args.dataset or "synthetic/room0")
    return load_config(config_path, overrides=args.overrides, extra=_cli_extra(args))


def default_run_folder(dataset_spec: str) -> Path:
    """``runs/<dataset>-<YYYYmmdd-HHMMSS>`` with the dataset spec made file-name safe."""
    stem = dataset_spec.strip("/").replace("/", "-").replace("\\", "-").lstrip(".-") or "run"
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def open_configured_dataset(cfg):
    """The dataset the config names, with the options every loader honours."""
    from semslam.data import open_dataset

    ds = cfg.dataset
    return open_dataset(
        ds.spec, root=ds.root, format=ds.format, stride=ds.stride, max_frames=ds.max_frames,
        depth_sparsity=ds.depth_sparsity, seed=cfg.seed, **ds.options,
    )


def run(args: argparse.Namespace) -> int:
    """Read the dataset with a progress bar and print a summary (the pipeline builds on this)."""
    from tqdm import tqdm

    from semslam.config.loader import save_config

    cfg = resolve(args)
    seq = open_configured_dataset(cfg)
    out = Path(args.output) if args.output else default_run_folder(cfg.dataset.spec)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    n_valid = 0
    for frame in tqdm(seq, desc=f"reading {seq.name}", unit="frame", file=sys.stderr):
        n_valid += int((frame.depth > 0).any())
    intr = seq.intrinsics
    print(f"dataset   {seq.name}")
    print(f"frames    {len(seq)} ({n_valid} with depth)")
    print(f"camera    {intr.width}x{intr.height} fx={intr.fx:.1f} fy={intr.fy:.1f} cx={intr.cx:.1f} cy={intr.cy:.1f}")
    print(f"poses     {'reference poses' if seq.has_poses else 'none'}")
    print(f"run       {out}")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run(args)
    except SemslamError as e:
        # argparse's style: the last line printed, exit status 2
        parser.exit(2, f"{PROG}: error: {e}\n")
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
