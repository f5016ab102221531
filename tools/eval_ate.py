#!/usr/bin/env python
"""ATE / RPE of one TUM trajectory against a reference, or of a run folder.

  python tools/eval_ate.py REFERENCE.txt ESTIMATE.txt [--align se3|sim3|none] [--delta 1] [--plot out.png]
  python tools/eval_ate.py RUN_FOLDER [semslam-eval options]      # same as semslam-eval RUN_FOLDER

Figures follow evo's definitions (see semslam/eval/trajectory.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from semslam.errors import SemslamError
from semslam.eval.trajectory import ate, read_tum, rpe


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and Path(argv[0]).is_dir():
        from semslam_app.eval_cli import main as run_main

        return run_main(argv)
    ap = argparse.ArgumentParser(
        prog="eval_ate.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("reference")
    ap.add_argument("estimate")
    ap.add_argument("--align", choices=["se3", "sim3", "none"], default="se3")
    ap.add_argument("--max-diff", type=float, default=0.01)
    ap.add_argument("--delta", type=int, default=1)
    ap.add_argument("--plot", default=None, help="write a top-view plot here")
    args = ap.parse_args(argv)
    try:
        ref, est = read_tum(args.reference), read_tum(args.estimate)
        res = ate(ref, est, align=args.align, max_diff=args.max_diff)
        s = res.stats
        print(f"poses {s.n} of {len(est)} (reference {len(ref)}), align {args.align}, scale {res.alignment.scale:.4f}")
        print(
            f"ATE  rmse {s.rmse * 100:.3f} cm  mean {s.mean * 100:.3f}  median {s.median * 100:.3f}  max "
            f"{s.max * 100:.3f}"
        )
        r = rpe(ref, est, delta=args.delta, max_diff=args.max_diff, align="sim3" if args.align == "sim3" else "none")
        print(
            f"RPE  delta {r.delta}: translation rmse {r.translation.rmse * 100:.3f} cm, rotation rmse "
            f"{r.rotation_deg.rmse:.3f} deg"
        )
        if args.plot:
            from semslam_app.eval_cli import plot_top_view

            print(f"plot: {plot_top_view(Path(args.plot), {0: res}, Path(args.estimate).name)}")
    except SemslamError as e:
        print(f"eval_ate.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
