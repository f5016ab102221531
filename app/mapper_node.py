"""A mapper worker process: one neural field for one (map, subspace).

The ``Mapper`` works in the subspace's local frame (its cube's centre c in its map's grid frame,
``semslam.keyframes.cube``): poses arrive in the grid frame, live meshes go to the viewer in the
map frame. The worker trains by the ``WorkerSchedule`` (continuously in realtime mode, else the
per-keyframe iteration budget, then the final refinement), publishes preview renders and a live
mesh every K seconds, checkpoints every K seconds, when parked and at stop to
``maps/<map>/<subspace>/checkpoint.pt`` (written then renamed), and runs at a lower OS priority
than the tracker. When it stops, finishes or retires (its map became non-active) it also writes
its optimiser state (``optimizer.pt``). A restarted worker (after a crash, or its map active again)
resumes from its checkpoint: weights and iteration count, and the optimiser state when it belongs
to that iteration count (``semslam.mapping.checkpoint.load_optimizer_state``; run.log says which),
and receives its keyframes again from the manager. Final sub-meshes (``mesh.ply``,
``mesh_semantic.ply``) are stored in the local frame of the subspace.
"""

from __future__ import annotations

import json
import os
import time
from typing import List, Optional, Set

import numpy as np

from semslam.geometry import transform_points
from semslam.ipc.arrays import to_array
from semslam.ipc.errors import KeyframeMissingError, TransportError
from semslam.ipc.keyframe_store import keyframe_arrays
from semslam.ipc.messages import (
    AssignMsg,
    DoneMsg,
    KeyframeMsg,
    KeyframeRemovedMsg,
    MeshMsg,
    PoseUpdatesMsg,
    PreviewMsg,
    StatsMsg,
)
from semslam.ipc.shm import FrameRing
from semslam.keyframes.cube import Cube
from semslam.keyframes.subspace import parse_key_id
from semslam.mapping.worker_core import StreamGate, WorkerSchedule
from semslam_app import runfolder
from semslam_app.appnode import AppNode
from semslam_app.labels import semantic_rgb
from semslam_app.meshes import mesh_arrays, to_local
from semslam_app.messages import KeyframeAckMsg, RunLogMsg, WorkerControlMsg, WorkerHelloMsg

#: keyframe depth kept for mesh culling: every CULL_STRIDE-th pixel; faces further than
#: CULL_MARGIN_M behind every keyframe's measured depth are culled
CULL_STRIDE = 4
CULL_MARGIN_M = 0.10
#: mapping without depth: the final mesh is culled behind the network's own depth, rendered from
#: every keyframe at 1 / LEARNED_CULL_STRIDE of the camera's resolution (periodic meshes: frusta only)
LEARNED_CULL_STRIDE = 16


def _subsample(depth: np.ndarray, stride: int) -> np.ndarray:
    """Nearest-neighbour ``(H / s, W / s)`` copy of ``depth`` matching ``Intrinsics.scaled(1 / s)``."""
    import cv2

    h, w = depth.shape
    size = (int(round(w / stride)), int(round(h / stride)))
    return cv2.resize(np.ascontiguousarray(depth, np.float32), size, interpolation=cv2.INTER_NEAREST)


def save_mapper(mapper, path) -> None:
    """Checkpoint ``mapper`` to ``path`` atomically (a crash mid-write keeps the previous one)."""
    from semslam.mapping.checkpoint import save_checkpoint

    tmp = path.with_name(f".{path.name}.tmp")
    save_checkpoint(mapper, tmp)
    os.replace(tmp, path)


def load_mapper(path, device: str):
    from semslam.mapping.checkpoint import load_checkpoint

    return load_checkpoint(path, device=device).mapper  # weights only: keyframes come again


class MapperNode(AppNode):
    def setup(self) -> None:
        import torch

        from semslam.mapping.mapper import Mapper, resolve_device
        torch.set_num_threads(1)  # measured: more threads on a small CPU cost more than they give
        rt = self.cfg.runtime
        self.map_id = int(self.spec.map_id)
        self.subspace = str(self.spec.subspace)
        self.key = parse_key_id(self.subspace)
        # the subspace as the manager placed it: the network lives in its map's grid frame
        self.cube = Cube.from_dict(self.spec.extra["cube"])
        self.center = self.cube.center
        self.bounds_min, self.bounds_max = self.cube.bounds(grown=True)
        self.palette = self.make_palette()
        self.dir = runfolder.subspace_dir(self.run_dir, self.map_id, self.subspace)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.ckpt = self.dir / runfolder.CHECKPOINT
        self.trained: Set[int] = set()
        self.optimizer_saved_at = -1  # iteration count of the optimiser state last written
        device = self.cfg.device
        if resolve_device(device).type == "cpu":
            self.say(f"torch CPU kernels: {torch.backends.cpu.get_cpu_capability()}")
        if self.ckpt.is_file():
            from semslam.mapping.checkpoint import load_optimizer_state

            self.mapper = load_mapper(self.ckpt, device)
            state = self.dir / runfolder.WORKER_STATE
            if state.is_file():
                self.trained = set(json.loads(state.read_text()).get("keyframes", []))
            why = load_optimizer_state(self.mapper, self.dir / runfolder.OPTIMIZER)
            kept = "optimiser state restored" if not why else f"optimiser state not kept: {why} (Adam starts afresh)"
            line = f"resumed from its checkpoint at iteration {self.mapper.iterations}, {kept}"
            self.say(line)
            self.notify(RunLogMsg(role=self.role, line=line))
        else:
            self.mapper = Mapper(self.cfg.mapping, self.intrinsics, self.bounds_min, self.bounds_max,
                                 centre=self.center, device=device, seed=self.cfg.seed)
        now = time.monotonic()
        self.sched = WorkerSchedule(realtime=rt.realtime, checkpoint_every_s=rt.checkpoint_every_s,
                                    preview_every_s=rt.preview_every_s, mesh_every_s=rt.mesh_every_s,
                                    idle_training=rt.idle_training, now=now)
        self.train_s = 0.0  # seconds spent in training steps (metrics.json run.workers)
        self.feed = self.pull(self.endpoints.worker(self.map_id, self.subspace), bind=True, hwm=100000)
        self.out = self.push(self.endpoints.workers_out)
        self.viewer = self.pub(self.endpoints.viewer) if self.cfg.viewer.mode != "none" else None
        self.chunk = 2
        self.cull_depths = {}  # keyframe id -> (H / s, W / s) depth, to cull surfaces no keyframe saw
        self.retiring = False
        self.done_sent = False
        self.last_loss = float("nan")
        self.last_lr = float("nan")  # the rate of the last step (the summary's: the final refinement's end)
        self.latest_pose: Optional[np.ndarray] = None
        yielding = rt.realtime and rt.realtime_mapping == "yield" and not self.endpoints.inline_arrays
        self.gate = StreamGate(rt.yield_idle_s) if yielding else None
        self.ring = None  # the source's frame ring, read for its count of written frames (yield)
        self.send(self.out, WorkerHelloMsg(role=self.role, map_id=self.map_id, subspace=self.subspace,
                                           keyframe_ids=self.mapper.keyframe_ids), timeout_s=float("inf"))

    # --- messages --------------------------------------------------------------------------------
    def _ack(self, ids: List[int], progress: bool = False) -> None:
        """Acknowledge ``ids``; ``progress``: report the iteration count even with nothing to ack."""
        if ids or progress:
            self.send(self.out, KeyframeAckMsg(keyframe_ids=ids, role=self.role, iterations=self.mapper.iterations),
                      timeout_s=float("inf"))

    def _on(self, msg) -> None:
        m = self.mapper
        if isinstance(msg, KeyframeMsg):
            k = msg.keyframe_id
            added = k not in m.keyframe_ids
            if not added:
                m.update_pose(k, msg.T_world_cam)
            else:
                try:
                    arrays = keyframe_arrays(msg.images)
                except KeyframeMissingError:
                    # the tracker culled it (ORB-SLAM3 merges redundant keyframes) after sending it;
                    # the removal message follows. Ack it: a lossless tracker waits for nothing else.
                    self.say(f"keyframe {k} was removed before it could be read: skipped")
                    self._ack([k])
                    return
                use_depth = self.cfg.mapping.use_depth  # without depth the keyframe's depth is never read
                # ... and the tracker's map points it saw, if any, hold the surface (mapping.w_points)
                points = to_array(msg.map_points) if msg.map_points is not None and not use_depth else None
                m.add_keyframe(k, arrays["rgb"], arrays["depth"] if use_depth else None, msg.T_world_cam,
                               semantic_rgb(self.palette, arrays.get("semantic")), points_cam=points)
                if use_depth:
                    self.cull_depths[k] = _subsample(arrays["depth"], CULL_STRIDE)
            self.latest_pose = msg.T_world_cam
            is_new = k not in self.trained
            self.trained.add(k)
            self._ack(self.sched.on_keyframe(k, is_new, added, msg.iterations))
        elif isinstance(msg, PoseUpdatesMsg):
            for k, T in msg.poses.items():
                if k in m.keyframe_ids:
                    m.update_pose(k, T)
            acks = []
            for k, n in sorted(msg.iterations.items()):
                acks += self.sched.owe_again(k, n, held=k in m.keyframe_ids)
            self._ack(acks)
        elif isinstance(msg, KeyframeRemovedMsg):
            for k in msg.keyframe_ids:
                self.cull_depths.pop(k, None)
                if k in m.keyframe_ids:
                    m.remove_keyframe(k)
                    self.sched.on_removed()
        elif isinstance(msg, AssignMsg) and msg.cube:
            # its map was merged into another, or a loop closure moved its keyframes together: the
            # same network and grid-frame poses, its grid frame moved (``Cube.reanchored``): meshes
            # and worker.json go out in the new map frame
            self.cube = Cube.from_dict(msg.cube)
            self._write_state()
        elif isinstance(msg, AssignMsg) and msg.full:
            keep = set(msg.keyframe_ids)
            for k in list(m.keyframe_ids):
                if k not in keep:
                    m.remove_keyframe(k)
                    self.sched.on_removed()
        elif isinstance(msg, WorkerControlMsg):
            if msg.command == "park":
                self.sched.park()
                self._checkpoint()
            elif msg.command == "unpark":
                self.sched.unpark()
            elif msg.command == "finish":
                self.sched.finish(msg.iterations)
                # the stream has ended: every keyframe alike from now on (half the final refinement on
                # the last few keyframes left the rest of the map under-trained)
                self.mapper.recent_fraction = 0.0
                # what it still owes is its last training: the rate decays to mapping.lr_final over it
                self.mapper.anneal(self.sched.owed)
                self.done_sent = False
            elif msg.command == "retire":
                self.retiring = True
                self.sched.finish(0)

    # --- outputs ---------------------------------------------------------------------------------
    def _checkpoint(self, optimizer: bool = False) -> None:
        """Save the network (and, ``optimizer``, its optimiser state: at stop, finish and retire)."""
        if self.mapper.iterations == 0 and not self.ckpt.exists():
            return
        if not self.mapper.keyframe_ids and self.ckpt.exists():
            # resumed and given no keyframe (a parked map's worker restarted and retired at once):
            # it trained on nothing, and the checkpoint on disk holds the keyframe poses this one lacks
            return
        t0 = time.monotonic()
        if optimizer:
            from semslam.mapping.checkpoint import save_optimizer_state

            # before the checkpoint: a crash between the two leaves moments newer than the weights,
            # which the next start sees by their iteration count and leaves out
            if self.optimizer_saved_at != self.mapper.iterations:
                save_optimizer_state(self.mapper, self.dir / runfolder.OPTIMIZER)
                self.optimizer_saved_at = self.mapper.iterations
        save_mapper(self.mapper, self.ckpt)
        self._write_state()
        now = time.monotonic()
        self.sched.did("checkpoint", now, now - t0)

    def _write_state(self) -> None:
        """``worker.json``: the keyframes trained, the iteration count and the cube (where the network sits)."""
        runfolder.write_json_atomic(self.dir / runfolder.WORKER_STATE, {
            "keyframes": sorted(self.trained), "iterations": self.mapper.iterations, **self.cube.to_dict()})

    def _preview(self) -> None:
        t0 = time.monotonic()
        if self.viewer is None or self.latest_pose is None:
            self.sched.did("preview", t0)
            return
        intr = self.intrinsics.scaled(self.cfg.runtime.preview_scale)
        r = self.mapper.render(self.latest_pose, intr, normals=False)
        self.publish(self.viewer, PreviewMsg(map_id=self.map_id, subspace=self.subspace,
                                             images={"rgb": r["rgb"], "depth": r["depth"],
                                                     "semantic": r.get("semantic_rgb")},
                                             step=self.mapper.iterations, losses={"loss": self.last_loss},
                                             T_world_cam=self.cube.pose_to_map(self.latest_pose)))
        now = time.monotonic()
        self.sched.did("preview", now, now - t0)

    def _cull_without_depth(self, mesh, final: bool):
        """A map learnt without depth, culled by the keyframes' frusta and, for the final mesh, by
        the learnt surface: faces more than ``CULL_MARGIN_M`` behind the depth the network renders
        from every keyframe (at 1 / ``LEARNED_CULL_STRIDE`` resolution) go, as faces behind the
        measured depth do with depth."""
        from semslam.mapping.meshing import cull_outside_frusta

        m = self.mapper
        ids = list(m.keyframe_ids)
        poses = np.stack([m.keyframe_pose(k) for k in ids])
        far = self.cfg.keyframes.far + 1.0
        if not final:
            return cull_outside_frusta(mesh, poses, self.intrinsics, max_depth=far)
        intr = self.intrinsics.scaled(1.0 / LEARNED_CULL_STRIDE)
        depths = []
        for T in poses:
            self.heartbeat()
            depths.append(m.render(T, intr, semantics=False, normals=False)["depth"])
        return cull_outside_frusta(mesh, poses, intr, depths=np.stack(depths), max_depth=far,
                                   depth_margin=CULL_MARGIN_M)

    def _mesh(self, voxel: float, final: bool):
        from semslam.mapping.meshing import color_vertices, cull_outside_frusta, extract_mesh, semantic_mesh

        t0 = time.monotonic()
        m = self.mapper

        def beating(fn):
            # a final mesh over a 5 m cube is tens of millions of queries, slow on a shared CPU:
            # stay alive for the supervisor between chunks
            def call(points):
                self.heartbeat()
                return fn(points)
            return call

        mesh = extract_mesh(beating(m.sdf), self.bounds_min, self.bounds_max, voxel)
        if not self.cfg.mapping.use_depth and len(mesh.faces) and m.keyframe_ids:
            mesh = self._cull_without_depth(mesh, final)
        ids = [k for k in m.keyframe_ids if k in self.cull_depths]
        if len(mesh.faces) and ids:
            # keep faces some keyframe saw: in its frustum and not behind its measured depth (the
            # network's guesses beyond walls and in unseen space go)
            poses = np.stack([m.keyframe_pose(k) for k in ids])
            depths = np.stack([self.cull_depths[k] for k in ids])
            mesh = cull_outside_frusta(mesh, poses, self.intrinsics.scaled(1.0 / CULL_STRIDE), depths=depths,
                                       max_depth=self.cfg.keyframes.far + 1.0, depth_margin=CULL_MARGIN_M)
        if len(mesh.faces) == 0:
            self.sched.did("mesh", time.monotonic(), time.monotonic() - t0)
            return None, None
        mesh = color_vertices(mesh, beating(m.color))
        sem = (semantic_mesh(mesh, beating(m.semantic_color), self.palette, self.cfg.semantics.max_distance)
               if final else None)
        self.heartbeat()
        self.sched.did("mesh", time.monotonic(), time.monotonic() - t0)
        if self.viewer is not None:
            v, f, c = mesh_arrays(mesh)
            v = transform_points(self.cube.T_map_grid, v).astype(v.dtype)  # the viewer shows the map frame
            sc = mesh_arrays(sem)[2] if sem is not None else None
            self.publish(self.viewer, MeshMsg(map_id=self.map_id, subspace=self.subspace, vertices=v, faces=f,
                                              colors=c, semantic_colors=sc))
        return mesh, sem

    def _write_meshes(self, final: bool) -> None:
        voxel = self.cfg.runtime.mesh_voxel if final else self.cfg.runtime.live_mesh_voxel
        mesh, sem = self._mesh(voxel, final)
        if mesh is None:
            return
        # sub-meshes live in the subspace's local frame (t_S = t_G - c); the run merges them back
        to_local(mesh, self.center).export(self.dir / runfolder.MESH)
        if sem is not None:
            to_local(sem, self.center).export(self.dir / runfolder.MESH_SEMANTIC)

    def _report(self) -> None:
        self._checkpoint(optimizer=True)
        self._write_meshes(final=True)
        msg = DoneMsg(role=self.role, summary=self.summary())
        self.send(self.out, msg, timeout_s=float("inf"))
        self.send(self.out, StatsMsg(role=self.role, values={"finished": 1}), timeout_s=float("inf"))
        self.done_sent = True

    # --- node ------------------------------------------------------------------------------------
    def step(self) -> bool:
        n = self.sched.iterations_allowed(self.chunk)
        msg = self.recv_nowait(self.feed) if n else self.recv(self.feed)
        while msg is not None:
            self._on(msg)
            msg = self.recv_nowait(self.feed)
        if self.stopping:
            return True
        n = self.sched.iterations_allowed(self.chunk)
        held = bool(n and self.mapper.keyframe_ids) and not self._stream_allows_training()
        if held:
            self.wait(0.05)
            n = 0
        if n and self.mapper.keyframe_ids:
            self.mapper.focus_ids = self.sched.relearning or None
            stats = self.mapper.step(n)
            self.last_loss = stats.loss
            self.last_lr = stats.lr
            # aim at about half a second per step so control messages are seen promptly
            self.train_s += stats.seconds
            per_it = stats.seconds / max(1, n)
            self.chunk = int(np.clip(0.5 / max(per_it, 1e-3), 1, 50))
            self._ack(self.sched.ran(n))
            if self.viewer is not None:
                self.publish(self.viewer, StatsMsg(role=self.role, values={
                    "loss": float(stats.loss), "iterations": int(stats.total_iterations),
                    "keyframes": len(self.mapper.keyframe_ids)}))
        now = time.monotonic()
        due = self.sched.due(now)
        if "checkpoint" in due:
            self._checkpoint()
            self._ack([], progress=True)  # the manager's count for the final refinement's split
        # while yielding to the tracker nothing new was trained: a preview or live mesh would only
        # take the CPU it yields (checkpoints stay on time: they guard what was trained in a pause)
        if not self.sched.finishing and not held:
            if "preview" in due:
                self._preview()
            if "mesh" in due:
                self._write_meshes(final=False)
        if self.sched.finished and not self.done_sent:
            self._report()
            if self.retiring:
                return False  # a non-active map's worker exits once its state is saved
        return True

    def _stream_allows_training(self) -> bool:
        """``runtime.realtime_mapping: yield``: no frame arrived for ``yield_idle_s`` (see ``StreamGate``)."""
        if self.gate is None:
            return True
        written = None
        try:
            if self.ring is None:
                self.ring = FrameRing.attach(self.endpoints.ring_name())
            written = self.ring.written
        except TransportError:
            pass  # no ring (yet, or any more): nothing to yield to
        return self.gate.may_train(time.monotonic(), written)

    def summary(self) -> dict:
        m = getattr(self, "mapper", None)
        return {"iterations": int(m.iterations) if m else 0, "keyframes": len(m.keyframe_ids) if m else 0,
                "map_id": self.map_id if m else -1, "subspace": getattr(self, "subspace", ""),
                "train_s": round(getattr(self, "train_s", 0.0), 1), "lr": float(getattr(self, "last_lr", "nan"))}

    def teardown(self) -> None:
        if getattr(self, "ring", None) is not None:
            self.ring.close()
        if getattr(self, "mapper", None) is not None and self.mapper.iterations > 0:
            try:
                self._checkpoint(optimizer=True)
            except Exception as e:  # a failed final checkpoint must not hide the stop
                self.say(f"checkpoint at stop failed: {e}")
