#!/usr/bin/env python
"""Mapper throughput against a plain reference, measured in the same run, alternating.

    python tools/bench_mapper.py [--json PATH] [--profiles cpu paper] [--device auto] [--threads 1]

Training: samples/s (and rays/s) of forward + backward + optimiser step at each profile's sizes,
batch and sampling. Reference: the same field, losses and sampling, but the hash encoding written
plainly (a Python loop over levels and the 8 corners, each an int64-indexed gather whose backward
is PyTorch's own), ``torch.optim.Adam`` over the whole table with default settings, and the colour
and semantic heads run on every sample (the mapper skips samples of negligible weight). Rendering:
rays/s of full-image novel-view rendering (coarse SDF march + fine band) for both.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Dict

import numpy as np
import torch
from torch import nn

from semslam.errors import SemslamError
from semslam.field.field import SemanticSDFField
from semslam.field.hashgrid import PRIMES, HashGridSpec
from semslam.geometry import Intrinsics, make_T
from semslam.mapping.config import MappingConfig
from semslam.mapping.mapper import Mapper, compute_losses, resolve_device
from semslam.render.image import render_image


class PlainHashEncoding(nn.Module):
    """Reference encoding: per level, per corner, ``table[offset + index]`` with int64 indices."""

    def __init__(self, spec: HashGridSpec, table: torch.Tensor) -> None:
        super().__init__()
        self.spec = spec
        self.layout = spec.level_layout()
        self.table = nn.Parameter(table.detach().clone())
        offs, o = [], 0
        for _, _, e in self.layout:
            offs.append(o)
            o += e
        self.offsets = offs

    @property
    def output_dim(self) -> int:
        return self.spec.output_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(0.0, 1.0)
        feats = []
        T = self.spec.table_size
        for (res, dense, _), off in zip(self.layout, self.offsets):
            pos = x * res
            lo = torch.minimum(pos.floor(), torch.tensor(res - 1.0, device=x.device)).clamp_min(0)
            fr = pos - lo
            lo = lo.long()
            acc = 0.0
            for bits in range(8):
                b = [(bits >> a) & 1 for a in range(3)]
                c = [lo[:, a] + b[a] for a in range(3)]
                if dense:
                    idx = c[0] + c[1] * (res + 1) + c[2] * (res + 1) ** 2
                else:
                    idx = ((c[0] * PRIMES[0]) ^ (c[1] * PRIMES[1]) ^ (c[2] * PRIMES[2])) % T
                w = torch.ones_like(fr[:, 0])
                for a in range(3):
                    w = w * (fr[:, a] if b[a] else 1.0 - fr[:, a])
                acc = acc + w[:, None] * self.table[off + idx]
            feats.append(acc)
        return torch.cat(feats, dim=-1)


def reference_field(field: SemanticSDFField) -> SemanticSDFField:
    """A copy of ``field`` (same weights and sizes) whose encoding is the plain one."""
    ref = SemanticSDFField(field.spec, field.bounds_min.cpu(), field.bounds_max.cpu()).to(field.bounds_min.device)
    ref.load_state_dict(field.state_dict())
    # the plain encoding keeps the textbook (entries, F) table
    ref.encoding = PlainHashEncoding(field.spec.grid, field.encoding.table.t())
    return ref


def box_room_frame(intr: Intrinsics, T: np.ndarray, half=(2.5, 1.5, 2.0)):
    """Depth and colour of the inside of an axis-aligned box room, seen from ``T``."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dw = d @ T[:3, :3].T
    h = np.array(half)
    with np.errstate(divide="ignore"):
        t = np.min(np.where(dw > 0, (h - T[:3, 3]) / dw, (-h - T[:3, 3]) / dw), axis=1)
    p = T[:3, 3] + t[:, None] * dw
    rgb = (128 + 100 * np.sin(4 * p)).clip(0, 255).astype(np.uint8)
    return rgb.reshape(intr.height, intr.width, 3), t.reshape(intr.height, intr.width).astype(np.float32)


def build_mapper(profile: str, device: str) -> Mapper:
    intr = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)
    cfg = MappingConfig(profile=profile)
    m = Mapper(cfg, intr, [-2.6, -1.6, -2.1], [2.6, 1.6, 2.1], device=device, seed=0)
    for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False)):
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        T = make_T(R, [0.5 * np.cos(a), 0.0, 0.5 * np.sin(a)])
        rgb, depth = box_room_frame(intr, T)
        m.add_keyframe(i, rgb, depth, T, rgb)
    return m


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def bench_profile(profile: str, device: str, rounds: int, iters: int) -> Dict[str, float]:
    m = build_mapper(profile, device)
    dev = m.device
    ref = reference_field(m.field)
    ref_opt = torch.optim.Adam(list(ref.parameters()), lr=m.cfg.lr)
    s = m.sharpness().detach()
    # The plain reference also evaluates the colour heads on every sample (no weight pruning).
    ref_cfg = dataclasses.replace(m.cfg, head_weight_threshold=0.0)

    def ref_step() -> int:
        batch = m.sample_batch()
        terms = compute_losses(ref, s, batch, ref_cfg)
        ref_opt.zero_grad()
        terms["total"].backward()
        ref_opt.step()
        return batch["t"].numel()

    # warm-up both (allocator, first-call costs)
    m.step(1)
    ref_step()
    t_ours = t_ref = 0.0
    n_ours = n_ref = 0
    for _ in range(rounds):
        _sync(dev)
        t0 = time.perf_counter()
        st = m.step(iters)
        _sync(dev)
        t_ours += time.perf_counter() - t0
        n_ours += st.samples
        t0 = time.perf_counter()
        for _ in range(iters):
            n_ref += ref_step()
        _sync(dev)
        t_ref += time.perf_counter() - t0
    rays_per_iter = m.cfg.rays_per_step
    samples_per_iter = n_ours / (rounds * iters)
    # rendering: one 160x120 novel view each, alternating
    T = make_T(np.eye(3), [0.2, 0.1, 0.3])
    m.render(T)
    t0 = time.perf_counter()
    m.render(T)
    _sync(dev)
    r_ours = time.perf_counter() - t0
    Tl = torch.as_tensor(T, dtype=torch.float32, device=dev)
    t0 = time.perf_counter()
    with torch.no_grad():
        render_image(ref, s, m.intrinsics, Tl, m.render_settings())
    _sync(dev)
    r_ref = time.perf_counter() - t0
    n_rays = m.intrinsics.width * m.intrinsics.height
    return {
        "samples_per_s": n_ours / t_ours,
        "reference_samples_per_s": n_ref / t_ref,
        "speedup": (n_ours / t_ours) / (n_ref / t_ref),
        "rays_per_s": rays_per_iter * rounds * iters / t_ours,
        "reference_rays_per_s": rays_per_iter * rounds * iters / t_ref,
        "ms_per_iteration": 1000 * t_ours / (rounds * iters),
        "reference_ms_per_iteration": 1000 * t_ref / (rounds * iters),
        "rays_per_iteration": rays_per_iter,
        "samples_per_iteration": samples_per_iter,
        "render_rays_per_s": n_rays / r_ours,
        "reference_render_rays_per_s": n_rays / r_ref,
        "render_speedup": r_ref / r_ours,
        "parameters": m.num_parameters,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_mapper", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--profiles", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: this machine is shared)")
    p.add_argument("--rounds", type=int, default=3, help="alternations of ours / reference")
    p.add_argument("--iters", type=int, default=None, help="iterations per round (default: 10 cpu, 2 paper on CPU)")
    args = p.parse_args(argv)
    try:
        torch.set_num_threads(args.threads)
        dev = resolve_device(args.device)
        results = {}
        for prof in args.profiles:
            iters = args.iters or (2 if (prof == "paper" and dev.type == "cpu") else 10)
            print(
                f"[bench] {prof} profile on {dev} ({args.rounds} x {iters} iterations each, alternating)...",
                file=sys.stderr,
            )
            results[prof] = bench_profile(prof, str(dev), args.rounds, iters)
    except SemslamError as e:
        print(f"bench_mapper: error: {e}", file=sys.stderr)
        return 2
    head = (f"{'profile':8} {'samples/s':>12} {'ref samples/s':>14} {'speedup':>8} {'rays/s':>9} {'ms/iter':>8} "
            f"{'render rays/s':>14} {'ref render':>11} {'params':>10}")
    print(f"device: {dev}, threads: {args.threads}")
    print(head)
    for prof, r in results.items():
        print(
            f"{prof:8} {r['samples_per_s']:12.0f} {r['reference_samples_per_s']:14.0f} {r['speedup']:7.2f}x "
            f"{r['rays_per_s']:9.0f} {r['ms_per_iteration']:8.1f} {r['render_rays_per_s']:14.0f} "
            f"{r['reference_render_rays_per_s']:11.0f} {r['parameters']:10d}"
        )
    if args.json:
        out = {k: dict(v, device=str(dev), threads=args.threads) for k, v in results.items()}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
