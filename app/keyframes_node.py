"""The keyframe manager process: keyframe set, subspace assignment, Atlas, routing to workers.

It wraps ``KeyframeManagerCore`` (assignment, re-assignment, Atlas) and ``TrainingCap`` (which
workers train). For every (map, subspace) that gets its first keyframe it asks the orchestrator to
start a worker, then feeds the worker its keyframes, pose updates and removals over the worker's
own PUSH socket (queued by ZeroMQ until the worker binds). A worker that (re)starts says hello with
the keyframes it holds; the manager answers with every keyframe of its subspace and the full
assignment, so a worker restarted from its checkpoint loses nothing.

Lossless mode: a keyframe is acknowledged to the tracker once every worker it went to has spent
its iteration budget on it. At the end of the stream, the active map's workers run their final
refinement, at most the cap at a time; the manager reports done when all have finished.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from semslam.geometry import Intrinsics
from semslam.ipc.keyframe_store import KeyframeRef, keyframe_arrays
from semslam.ipc.messages import (AssignMsg, DoneMsg, KeyframeMsg, KeyframeRemovedMsg, MapEventMsg, PoseUpdatesMsg,
                                  StatsMsg)
from semslam.keyframes.manager import KeyframeManagerCore, Routing
from semslam.keyframes.subspace import key_id
from semslam.mapping.worker_core import TrainingCap
from semslam.tracking.base import MapEvent
from semslam_app.appnode import AppNode
from semslam_app.grid import SubspaceGrid
from semslam_app.messages import (EndOfStreamMsg, KeyframeAckMsg, WorkerControlMsg, WorkerHelloMsg,
                                  WorkerRequestMsg)
from semslam_app.supervisor import mapper_role

WorkerKey = Tuple[int, Tuple[int, int, int]]


class KeyframesNode(AppNode):
    def setup(self) -> None:
        self.core = KeyframeManagerCore(self.cfg.keyframes)  # works in each map's grid frame (see grid.py)
        self.grid = SubspaceGrid(self.cfg.keyframes.subspace_size, self.cfg.runtime.subspace_anchor)
        self.cap = TrainingCap(self.cfg.runtime.max_training_workers)
        self.realtime = self.cfg.runtime.realtime
        self.from_tracker = self.pull(self.endpoints.tracker)
        self.from_workers = self.pull(self.endpoints.workers_out, bind=True)
        self.to_tracker = self.push(self.spec.tracker_acks)
        self.to_orchestrator = self.push(self.endpoints.heartbeat, hwm=1000)
        self.viewer = self.pub(self.endpoints.viewer) if self.cfg.viewer.mode != "none" else None
        self.worker_socks: Dict[str, object] = {}
        self.retired: Set[str] = set()
        self.pending: Dict[int, Set[str]] = {}  # keyframe id -> workers still spending its budget
        self.kf_msgs: Dict[int, KeyframeMsg] = {}  # the keyframe message of every keyframe held
        self.ended = False
        self.finishing: Set[str] = set()
        self.finished: Set[str] = set()
        self.reported = False

    # --- workers ---------------------------------------------------------------------------------
    def _role(self, wk: WorkerKey) -> str:
        return mapper_role(wk[0], key_id(wk[1]))

    def _worker(self, wk: WorkerKey):
        role = self._role(wk)
        sock = self.worker_socks.get(role)
        if sock is None:
            size = self.cfg.keyframes.subspace_size
            lo, hi = self.grid.bounds(wk[0], wk[1])
            self.send(self.to_orchestrator, WorkerRequestMsg(map_id=wk[0], subspace=key_id(wk[1]),
                                                             center=self.grid.center(wk[0], wk[1]), bounds_min=lo,
                                                             bounds_max=hi), timeout_s=float("inf"))
            # connect-side PUSH: messages queue until the worker binds its address
            sock = self.push(self.endpoints.worker(wk[0], key_id(wk[1])), hwm=100000)
            self.worker_socks[role] = sock
            if self.viewer is not None:
                self.publish(self.viewer, StatsMsg(role=self.role, values={
                    "subspace": key_id(wk[1]), "map": int(wk[0]), "size": float(size)}))
        return sock

    def _to_worker(self, wk: WorkerKey, msg) -> None:
        if self._role(wk) in self.retired:
            return
        self.send(self._worker(wk), msg, timeout_s=float("inf"))

    def _command(self, role: str, command: str, iterations: int = 0) -> None:
        sock = self.worker_socks.get(role)
        if sock is not None and role not in self.retired:
            self.send(sock, WorkerControlMsg(command=command, iterations=iterations), timeout_s=float("inf"))

    def _keyframe_for(self, kf_id: int) -> KeyframeMsg:
        rec = self.core.keyframe(kf_id)
        base = self.kf_msgs[kf_id]
        return KeyframeMsg(keyframe_id=kf_id, map_id=rec.map_id, timestamp=rec.timestamp,
                           T_world_cam=self.grid.to_world(rec.map_id, rec.T_world_cam),
                           images=base.images, intrinsics=base.intrinsics)

    def _route(self, routing: Routing, new_kf: Optional[int] = None) -> None:
        for wk in routing.start_workers:
            self._worker(wk)
        # the cap first: a worker must know it trains before the keyframe it trains on arrives
        fed = [self._role(wk) for wk in sorted(routing.added) if self._role(wk) not in self.retired]
        if fed:
            to_park, to_unpark = self.cap.fed(fed)
            for r in to_park:
                self._command(r, "park")
            for r in to_unpark:
                self._command(r, "unpark")
        for wk, ids in sorted(routing.removed.items()):
            self._to_worker(wk, KeyframeRemovedMsg(keyframe_ids=ids, map_id=wk[0]))
        for wk, ids in sorted(routing.updated.items()):
            self._to_worker(wk, PoseUpdatesMsg(map_id=wk[0], poses={
                k: self.grid.to_world(wk[0], self.core.keyframe(k).T_world_cam) for k in ids}))
        for wk, ids in sorted(routing.added.items()):
            role = self._role(wk)
            if role in self.retired:
                continue
            for k in ids:
                if k == new_kf and not self.realtime:
                    self.pending.setdefault(k, set()).add(role)
                self._to_worker(wk, self._keyframe_for(k))
        if new_kf is not None and not self.realtime and not self.pending.get(new_kf):
            self._ack([new_kf])  # touched no live worker: nothing to wait for

    def _ack(self, ids: List[int]) -> None:
        for k in ids:
            self.pending.pop(k, None)
        self.send(self.to_tracker, KeyframeAckMsg(keyframe_ids=ids, role=self.role), timeout_s=float("inf"))

    def _retire(self, wks) -> None:
        for wk in wks:
            role = self._role(wk)
            self._command(role, "retire")
            self.retired.add(role)
            self.cap.retire(role)
            self._release(role)

    def _release(self, role: str) -> None:
        """Drop ``role`` from every pending acknowledgement (retired or finished)."""
        done = []
        for k, roles in self.pending.items():
            roles.discard(role)
            if not roles:
                done.append(k)
        if done:
            self._ack(done)

    # --- tracker messages ------------------------------------------------------------------------
    def _on_tracker(self, msg) -> None:
        if isinstance(msg, MapEventMsg):
            change = self.core.on_map_event(MapEvent(kind=msg.event, map_id=msg.map_id, frame_index=msg.frame_index,
                                                     detail=msg.detail))
            self._retire(change.stop_workers + change.discard_workers)
            for wk in change.start_workers:  # a parked map active again: its workers resume from checkpoints
                self.retired.discard(self._role(wk))
                self.worker_socks.pop(self._role(wk), None)
                self._worker(wk)
            if change.removed_keyframes:
                for k in change.removed_keyframes:
                    self.kf_msgs.pop(k, None)
            if self.viewer is not None:
                self.publish(self.viewer, MapEventMsg(event=msg.event, map_id=msg.map_id,
                                                      frame_index=msg.frame_index, detail=msg.detail))
        elif isinstance(msg, KeyframeMsg):
            arrays = keyframe_arrays(msg.images)
            intr = Intrinsics.from_dict(msg.intrinsics)
            self.kf_msgs[msg.keyframe_id] = msg
            self.grid.anchor_map(msg.map_id, msg.T_world_cam)
            routing = self.core.add_keyframe(msg.keyframe_id, msg.map_id, msg.timestamp,
                                             self.grid.to_grid(msg.map_id, msg.T_world_cam), intr,
                                             depth=arrays["depth"], images=msg.images)
            self._route(routing, new_kf=msg.keyframe_id)
        elif isinstance(msg, PoseUpdatesMsg):
            self._route(self.core.update_poses({k: self.grid.to_grid(msg.map_id, T) for k, T in msg.poses.items()}))
        elif isinstance(msg, KeyframeRemovedMsg):
            routing = self.core.remove_keyframes(msg.keyframe_ids)
            for k in msg.keyframe_ids:
                self.kf_msgs.pop(k, None)
            self._route(routing)
        elif isinstance(msg, EndOfStreamMsg):
            self.ended = True
            active = [self._role(wk) for wk in self.core.workers() if self._role(wk) not in self.retired]
            self.finishing = set(active)
            for r in self.cap.finish_order(active):
                self._command(r, "finish", self.cfg.runtime.final_iterations)
            self.say(f"end of stream: {len(self.core)} keyframes in {len(self.worker_socks)} subspace(s); "
                     f"final refinement of {len(active)} worker(s)")

    # --- worker messages -------------------------------------------------------------------------
    def _on_worker(self, msg) -> None:
        if isinstance(msg, WorkerHelloMsg):
            wk = (msg.map_id, tuple(int(v) for v in msg.subspace.split("_")))
            held = set(msg.keyframe_ids)
            ids = self.core.keyframes_of(wk[0], wk[1])
            sock = self._worker(wk)
            for k in ids:
                self.send(sock, self._keyframe_for(k), timeout_s=float("inf"))
            self.send(sock, AssignMsg(map_id=wk[0], subspace=msg.subspace, keyframe_ids=ids,
                                      removed=sorted(held - set(ids)), full=True, center=self.grid.center(wk[0], wk[1])),
                      timeout_s=float("inf"))
            role = msg.role
            if role not in self.cap.training:
                self._command(role, "park")
            if self.ended and role in self.finishing and role not in self.finished:
                # restarted during the final phase: run it again if it was its turn
                self._command(role, "finish", self.cfg.runtime.final_iterations)
        elif isinstance(msg, KeyframeAckMsg):
            done = []
            for k in msg.keyframe_ids:
                roles = self.pending.get(k)
                if roles is not None:
                    roles.discard(msg.role)
                    if not roles:
                        done.append(k)
            if done:
                self._ack(done)
        elif isinstance(msg, DoneMsg):
            if msg.role in self.finishing and msg.role not in self.finished:
                self.finished.add(msg.role)
                nxt = self.cap.next_to_finish()
                if nxt is not None:
                    self._command(nxt, "finish", self.cfg.runtime.final_iterations)

    # --- node ------------------------------------------------------------------------------------
    def step(self) -> bool:
        for sock in self.poll([self.from_tracker, self.from_workers]):
            msg = self.recv_nowait(sock)
            while msg is not None:
                (self._on_tracker if sock is self.from_tracker else self._on_worker)(msg)
                msg = self.recv_nowait(sock)
        if self.ended and not self.reported and self.finished >= self.finishing:
            self.reported = True
            self.send(self.to_orchestrator, DoneMsg(role=self.role, summary=self.summary()), timeout_s=float("inf"))
        return True

    def summary(self) -> dict:
        return {"keyframes": len(self.core), "workers": len(self.worker_socks), "maps": len(self.core.atlas.maps),
                "complete": bool(self.reported)}
