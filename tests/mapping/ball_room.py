"""The analytic scene of the mapping tests: a ball inside a box room, ray cast exactly.

The tests put this folder on sys.path (as tests/ipc does for its helpers)."""

from __future__ import annotations

import numpy as np


def cast_ball_room(T, intr, half=1.0, c=np.zeros(3), r=0.35):
    """Per pixel of ``intr`` seen from ``T_world_cam: (4, 4)``: the z-depth ``t: (H*W,)``, the surface
    point ``p: (H*W, 3)`` and ``ball: (H*W,) bool`` (the ball of radius ``r`` at ``c`` is hit before
    the walls of the room ``[-half, half]^3``)."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dw = d @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore"):
        tb = np.min(np.where(dw > 0, (half - o) / dw, (-half - o) / dw), axis=1)
    oc = o - c
    b = dw @ oc
    a = (dw * dw).sum(1)
    disc = b * b - a * (oc @ oc - r * r)
    ts = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    ts = np.where(ts > 0, ts, np.inf)
    t = np.minimum(tb, ts)
    return t, o + t[:, None] * dw, ts < tb
