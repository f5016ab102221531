"""The viewer layout, built in code once per run: a 3D view, the camera images, previews and plots.

The layout names no mapper worker: each preview view shows every network's render side by side
(``paths.preview_root(channel)/**``, each network's tile placed by a 2D translation when it first
reports), and the plots take every network's series by name. So the layout is sent once, and a
network that starts later needs no new layout. The viewer sends it when the first frame with a
pose and depth arrives, with the 3D view's eye framing what that frame sees and its grid on the
floor found in it (``semslam.viz.framing``): rerun's default eye frames the subspace boxes, metres
larger than the room.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from semslam.viz import paths
from semslam.viz.framing import Eye

PREVIEW_CHANNELS = ("rgb", "depth", "semantic")


def world_view(semantic: bool = False, eye: Optional[Eye] = None,
               floor: Optional[Tuple[np.ndarray, float]] = None) -> rrb.Spatial3DView:
    """The 3D world: camera, trajectory, keyframes, subspace boxes and the RGB meshes, or with
    ``semantic`` the semantic meshes in their place (two tabs: the user toggles between them).
    ``eye``: where the view looks from (an orbit eye; rerun's default without); ``floor``: the
    plane ``(normal, d)``, ``normal . p = d``, the grid lies in (rerun's default: the plane through
    the origin normal to the ViewCoordinates' up)."""
    hide = paths.MESH if semantic else paths.MESH_SEMANTIC
    controls = None
    if eye is not None:
        controls = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=np.asarray(eye.position, np.float32),
                                     look_target=np.asarray(eye.look_target, np.float32),
                                     eye_up=np.asarray(eye.eye_up, np.float32))
    grid = None
    if floor is not None:
        grid = rrb.LineGrid3D(visible=True, plane=rr.components.Plane3D(np.asarray(floor[0], np.float32),
                                                                        float(floor[1])))
    # the camera's depth and label images would show in 3D as a colour-mapped point cloud over the
    # mesh: only the RGB image, on the frustum's image plane
    return rrb.Spatial3DView(origin=paths.WORLD, contents=["+ $origin/**", f"- {hide}/**", f"- {paths.CAMERA_DEPTH}",
                                                           f"- {paths.CAMERA_SEMANTIC}"],
                             name="world (semantic mesh)" if semantic else "world", eye_controls=controls,
                             line_grid=grid)


def build_blueprint(eye: Optional[Eye] = None, floor: Optional[Tuple[np.ndarray, float]] = None) -> rrb.Blueprint:
    """Layout: the 3D world on the left (tabs: RGB mesh, semantic mesh; both with ``eye`` and
    ``floor``, see ``world_view``); on the right the camera's RGB / depth / semantics, every
    network's preview renders, the loss and keyframe plots with the active map, and the run log.
    It opens on the ``frame`` timeline, following the newest data."""
    camera = rrb.Horizontal(
        *(rrb.Spatial2DView(origin=paths.CAMERA, contents=f"{paths.CAMERA_IMAGE}/{ch}", name=f"camera {ch}")
          for ch in PREVIEW_CHANNELS),
    )
    previews = rrb.Horizontal(
        *(rrb.Spatial2DView(origin=paths.preview_root(ch), name=f"network {ch}") for ch in PREVIEW_CHANNELS),
    )
    plots = rrb.Horizontal(
        rrb.TimeSeriesView(origin=paths.stats_root("log10_loss"), name="loss (log10)",
                           plot_legend=rrb.PlotLegend(corner="LeftBottom")),
        rrb.TimeSeriesView(origin=paths.STATS, name="keyframes, map",
                           contents=[f"+ {paths.STATS}/**", f"- {paths.stats_root('log10_loss')}/**",
                                     f"+ {paths.ACTIVE_MAP}"],
                           plot_legend=rrb.PlotLegend(corner="LeftTop")),
        rrb.TextLogView(origin=paths.LOG, name="log"),
        column_shares=[2, 2, 3],
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(world_view(eye=eye, floor=floor), world_view(semantic=True, eye=eye, floor=floor), active_tab=0),
            rrb.Vertical(camera, previews, plots, row_shares=[1, 1, 1]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=paths.FRAME_TIMELINE, play_state="following"),
        collapse_panels=True,
    )
