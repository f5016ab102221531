"""The viewer process: the only process that imports rerun (through ``semslam.viz``).

It subscribes to the droppable viewer feed (tracker poses and camera images, keyframe poses,
map events, subspaces from the manager, previews, losses and meshes from the workers) and logs
them in the mode of ``viewer.mode`` (``save`` writes ``recording.rrd`` into the run folder). The
feed is PUB/SUB: when this process is slow or dead, publishers drop messages and SLAM goes on.
"""

from __future__ import annotations

import json
from typing import Dict, List, Set

import numpy as np

from semslam.ipc.arrays import to_array
from semslam.ipc.messages import MapEventMsg, MeshMsg, PoseUpdatesMsg, PreviewMsg, StatsMsg, TrackMsg
from semslam.keyframes.cube import Cube
from semslam.keyframes.subspace import parse_key_id
from semslam.tracking.base import MapEventKind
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
        self.init_state()

    def init_state(self) -> None:
        """What the node remembers between messages (``setup`` calls it; tests drive ``_on`` after it)."""
        self.positions: Dict[int, List[np.ndarray]] = {}
        self.kf_poses: Dict[int, np.ndarray] = {}
        self.kf_maps: Dict[int, int] = {}
        self.cubes: Dict[tuple, Cube] = {}  # (map, subspace key) -> where its network is
        self.merged_into: Dict[int, int] = {}  # absorbed map -> the map a merge welded it into
        self.active_map = 0
        self.last_frame = 0
        # the camera images come at runtime.viewer_image_scale: the pinhole of every frame has their size
        s = float(self.cfg.runtime.viewer_image_scale)
        self.camera_intrinsics = self.intrinsics.scaled(s) if s < 1.0 else self.intrinsics  # as the tracker sends
        self.events_seen: Set[tuple] = set()  # map events logged (tracker and manager both publish them)

    def _on(self, msg) -> None:
        v = self.viewer
        if isinstance(msg, TrackMsg):
            self.last_frame = msg.frame_index
            if msg.T_world_cam is not None:
                self.positions.setdefault(msg.map_id, []).append(msg.T_world_cam[:3, 3].copy())
            v.log_frame(msg.frame_index, self.camera_intrinsics, msg.T_world_cam, timestamp=msg.timestamp)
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
            # the frame's pose came with its TrackMsg: only the images here (one transform per frame)
            v.log_frame(msg.step, intr, None, rgb=images.get("rgb"), depth=images.get("depth"),
                        semantic=images.get("semantic"))
        elif isinstance(msg, PreviewMsg):
            images = {k: to_array(a) for k, a in msg.images.items() if a is not None}
            v.log_preview(msg.map_id, parse_key_id(msg.subspace), msg.step, rgb=images.get("rgb"),
                          depth=images.get("depth"), semantic=images.get("semantic"), frame_index=self.last_frame)
        elif isinstance(msg, MeshMsg):
            colors = to_array(msg.colors) if msg.colors is not None else None
            sem = to_array(msg.semantic_colors) if msg.semantic_colors is not None else None
            v.log_mesh(msg.map_id, parse_key_id(msg.subspace), to_array(msg.vertices), to_array(msg.faces),
                       vertex_colors=colors, semantic_colors=sem, frame_index=self.last_frame)
        elif isinstance(msg, StatsMsg):
            wk = parse_mapper_role(msg.role)
            if wk is not None and "iterations" in msg.values:
                vals = {k: float(x) for k, x in msg.values.items() if k != "iterations" and isinstance(x, (int, float))}
                v.log_stats(wk[0], parse_key_id(wk[1]), int(msg.values["iterations"]), vals,
                            frame_index=self.last_frame)
            elif msg.role == "keyframes" and "cube" in msg.values:
                cube = Cube.from_dict(json.loads(str(msg.values["cube"])))
                wk = (int(msg.values["map"]), cube.key)
                if wk not in self.cubes:
                    c = cube.local_to_map(np.zeros((1, 3)))[0]
                    v.log_text(f"map {wk[0]}: network {cube.id} started, a {cube.size:g} m cube (+ {cube.margin:g} m "
                               f"margin) centred at ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f})", frame_index=self.last_frame)
                self.cubes[wk] = cube  # a merge re-anchored its map: the box moves
                v.log_subspaces(self.cubes, active_map=self.active_map, frame_index=self.last_frame,
                                merged_into=self.merged_into)
        elif isinstance(msg, MapEventMsg):
            event = (msg.event.value, msg.map_id, msg.frame_index)
            if event in self.events_seen:  # the same event from the tracker and from the manager: one line
                return
            self.events_seen.add(event)
            changed = msg.map_id != self.active_map
            if msg.event is MapEventKind.MAP_MERGE and msg.from_map is not None and msg.from_map >= 0:
                self.merged_into[int(msg.from_map)] = int(msg.map_id)
                changed = True
            self.active_map = msg.map_id
            v.log_active_map(msg.map_id, msg.frame_index, f"{msg.event.value} {msg.detail}".strip())
            if changed and self.cubes:  # the new active map's boxes highlighted, the old ones grey
                v.log_subspaces(self.cubes, active_map=self.active_map, frame_index=msg.frame_index,
                                merged_into=self.merged_into)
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
            v.close(compact=False)  # the CLI compacts recording.rrd once every process stopped
