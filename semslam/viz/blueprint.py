"""The viewer layout, built in code: a 3D view, the camera images, previews and plots."""

from __future__ import annotations

from typing import Sequence

import rerun.blueprint as rrb

from semslam.keyframes.atlas import WorkerKey
from semslam.keyframes.subspace import key_id
from semslam.viz import paths


def build_blueprint(workers: Sequence[WorkerKey] = ()) -> rrb.Blueprint:
    """Layout: the 3D world on the left; on the right the camera's RGB / depth / semantics, a tab
    of preview renders per mapper worker in ``workers``, the loss curves and the run status."""
    camera = rrb.Horizontal(
        rrb.Spatial2DView(origin=paths.CAMERA, contents=f"{paths.CAMERA_RGB}", name="rgb"),
        rrb.Spatial2DView(origin=paths.CAMERA, contents=f"{paths.CAMERA_DEPTH}", name="depth"),
        rrb.Spatial2DView(origin=paths.CAMERA, contents=f"{paths.CAMERA_SEMANTIC}", name="semantic"),
    )
    right = [camera]
    if workers:
        tabs = [
            rrb.Horizontal(
                *(rrb.Spatial2DView(origin=paths.preview_path(m, k, ch), name=ch)
                  for ch in ("rgb", "depth", "semantic")),
                name=f"map {m} / {key_id(k)}",
            )
            for m, k in sorted(workers)
        ]
        right.append(rrb.Tabs(*tabs, name="previews"))
    right.append(rrb.Horizontal(
        rrb.TimeSeriesView(origin=paths.MAPPER, name="mapper losses"),
        rrb.TimeSeriesView(origin=paths.ACTIVE_MAP, name="active map"),
        rrb.TextLogView(origin=paths.LOG, name="log"),
    ))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=paths.WORLD, name="world"),
            rrb.Vertical(*right),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
