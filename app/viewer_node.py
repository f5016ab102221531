"""The viewer process: the only process that imports rerun (through ``semslam.viz``).

It subscribes to the droppable viewer feed (tracker poses and camera images, keyframe poses,
map events, subspaces from the manager, previews, losses and meshes from the workers) and logs
them in the mode of ``viewer.mode`` (``save`` writes ``recording.rrd`` into the run folder). The
feed is PUB/SUB: when this process is slow or dead, publishers drop messages and SLAM goes on.
"""

from __future__ import annotations

import json
from typing import Dict, List

import numpy as np

from semslam.ipc.arrays import to_array
from semslam.ipc.messages import MapEventMsg, MeshMsg, PoseUpdatesMsg, PreviewMsg, StatsMsg, TrackMsg
from semslam.keyframes.cube import Cube
from semslam.keyframes.subspace import parse_key_id
from semslam_app import runfolder
from semslam_app.appnode import AppNode
from semslam_app.supervisor import parse_mapper_role

#: log the trajectory polyline every n-th frame (it is re-sent whole each time)
TRAJECTORY_EVERY = 10


class ViewerNode(AppNode):
    def setup(self) -> None:
        from semslam.viz.viewer import Viewer
        self.viewer = Viewer(self.cfg.viewer, recording_path=self.run_dir / runfolder.RECORDING,
                             recording_id=self.endpoints.run_id)
        palette = self.make_palette()
        self.viewer.log_classes(palette.colours, palette.names)
        for kind, url in self.viewer.urls.items():
            self.say(f"rerun {kind}: {url}")
        self.feed = self.sub(self.endpoints.viewer, bind=True, hwm=1000)
        self.positions: Dict[int, List[np.ndarray]] = {}
        self.kf_poses: Dict[int, np.ndarray] = {}
        self.kf_maps: Dict[int, int] = {}
        self.cubes: Dict[tuple, Cube] = {}  # (map, subspace key) -> where its network is
        self.active_map = 0
        self.last_frame = 0

    def _on(self, msg) -> None:
        v = self.viewer
        if isinstance(msg, TrackMsg):
            self.last_frame = msg.frame_index
            if msg.T_world_cam is not None:
                self.positions.setdefault(msg.map_id, []).append(msg.T_world_cam[:3, 3].copy())
            v.log_frame(msg.frame_index, self.intrinsics, msg.T_world_cam, timestamp=msg.timestamp)
            if msg.keyframe_id is not None and msg.T_world_cam is not None:
                self.kf_poses[msg.keyframe_id] = msg.T_world_cam
                self.kf_maps[msg.keyframe_id] = msg.map_id
                v.log_keyframes(self.kf_poses, self.kf_maps, frame_index=msg.frame_index)
            if msg.frame_index % TRAJECTORY_EVERY == 0:
                v.log_trajectory({m: np.array(p) for m, p in self.positions.items()}, frame_index=msg.frame_index)
        elif isinstance(msg, PreviewMsg) and msg.subspace == "camera":
            images = {k: to_array(a) for k, a in msg.images.items() if a is not None}
            scale = float(msg.losses.get("scale", 1.0))
            intr = self.intrinsics.scaled(scale) if scale != 1.0 else self.intrinsics
            v.log_frame(msg.step, intr, msg.T_world_cam, rgb=images.get("rgb"), depth=images.get("depth"),
                        semantic=images.get("semantic"))
        elif isinstance(msg, PreviewMsg):
            images = {k: to_array(a) for k, a in msg.images.items() if a is not None}
            v.log_preview(msg.map_id, parse_key_id(msg.subspace), msg.step, rgb=images.get("rgb"),
                          depth=images.get("depth"), semantic=images.get("semantic"))
        elif isinstance(msg, MeshMsg):
            colors = to_array(msg.colors) if msg.colors is not None else None
            v.log_mesh(msg.map_id, parse_key_id(msg.subspace), to_array(msg.vertices), to_array(msg.faces),
                       vertex_colors=colors)
        elif isinstance(msg, StatsMsg):
            wk = parse_mapper_role(msg.role)
            if wk is not None and "iterations" in msg.values:
                vals = {k: float(x) for k, x in msg.values.items() if k != "iterations" and isinstance(x, (int, float))}
                v.log_stats(wk[0], parse_key_id(wk[1]), int(msg.values["iterations"]), vals)
            elif msg.role == "keyframes" and "cube" in msg.values:
                cube = Cube.from_dict(json.loads(str(msg.values["cube"])))
                self.cubes[(int(msg.values["map"]), cube.key)] = cube
                v.log_subspaces(self.cubes, active_map=self.active_map, frame_index=self.last_frame)
        elif isinstance(msg, MapEventMsg):
            self.active_map = msg.map_id
            v.log_active_map(msg.map_id, msg.frame_index, f"{msg.event.value} {msg.detail}".strip())
        elif isinstance(msg, PoseUpdatesMsg):
            for k, T in msg.poses.items():
                self.kf_poses[k] = T
                self.kf_maps.setdefault(k, msg.map_id)
            v.log_keyframes(self.kf_poses, self.kf_maps, frame_index=self.last_frame)

    def step(self) -> bool:
        msg = self.recv(self.feed)
        n = 0
        while msg is not None:
            self._on(msg)
            n += 1
            # bounded, so a busy feed cannot keep a stop request waiting
            msg = self.recv_nowait(self.feed) if n < 200 else None
        return True

    def teardown(self) -> None:
        v = getattr(self, "viewer", None)
        if v is not None:
            if self.positions:
                v.log_trajectory({m: np.array(p) for m, p in self.positions.items()}, frame_index=self.last_frame)
            v.close()
