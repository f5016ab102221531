"""The keyframe manager process: keyframe set, subspace grids, Atlas, routing to workers, budgets.

It wraps ``KeyframeManagerCore`` (placement, assignment, re-assignment, Atlas) and ``TurnTable``
(which workers train). For every (map, subspace) that gets its first keyframe it asks the
orchestrator to start a worker with its cube (``semslam.keyframes.cube.Cube``), then feeds the
worker its keyframes (posed in the map's grid frame, with the iterations this worker owes each
new one: its share of ``runtime.iterations_per_keyframe`` by pixels), pose updates and removals
over the worker's own PUSH socket (queued by ZeroMQ until the worker binds). A worker that
(re)starts says hello with the keyframes it holds; the manager answers with every keyframe of its
subspace and the full assignment, so a worker restarted from its checkpoint loses nothing.

Non-active maps: when the tracker starts a new map or returns to an earlier one, the map that was
active is parked: its workers are told to retire (checkpoint, final mesh, exit) and the
orchestrator that they are parked (``WorkerParkedMsg``: their exit restarts nothing). What the
tracker says of a parked map's keyframes meanwhile (pose updates, removals, keyframes newly in one
of its subspaces) is applied to the core and kept there, not sent to a worker that is gone: when
the map is active again (MAP_RETURN) its workers are asked for again, start from their
checkpoints, and their hello is answered with every keyframe of their subspace at its current
pose and the full assignment, so nothing said while they were parked is lost.

Lossless mode: a keyframe is acknowledged to the tracker once every worker it went to has spent
its share on it. At the end of the stream, the active map's workers run their final refinement
(``runtime.final_iterations`` split by keyframes and to even out iterations per keyframe); the
manager reports done when all finished.
"""

from __future__ import annotations

import json
from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from semslam.geometry import Intrinsics, invert_T, rotation_angle_deg, transform_points
from semslam.ipc.arrays import to_array
from semslam.ipc.keyframe_store import keyframe_arrays
from semslam.ipc.messages import (
    AssignMsg,
    DoneMsg,
    KeyframeMsg,
    KeyframeRemovedMsg,
    MapEventMsg,
    PoseUpdatesMsg,
    StatsMsg,
)
from semslam.keyframes.grid import backfill_budget, budget_split, final_split
from semslam.keyframes.manager import KeyframeManagerCore, Routing
from semslam.keyframes.subspace import key_id, parse_key_id
from semslam.mapping.worker_core import TurnTable
from semslam.tracking.base import MapEvent, MapEventKind
from semslam_app.appnode import AppNode
from semslam_app.messages import (
    EndOfStreamMsg,
    KeyframeAckMsg,
    RunLogMsg,
    WorkerControlMsg,
    WorkerHelloMsg,
    WorkerParkedMsg,
    WorkerRequestMsg,
)
from semslam_app.supervisor import mapper_role

WorkerKey = Tuple[int, Tuple[int, int, int]]


class KeyframesNode(AppNode):
    def setup(self) -> None:
        self.core = KeyframeManagerCore(self.cfg.keyframes)
        self.turns = TurnTable(self.cfg.runtime.max_training_workers)
        self.realtime = self.cfg.runtime.realtime
        self.from_tracker = self.pull(self.endpoints.tracker)
        self.from_workers = self.pull(self.endpoints.workers_out, bind=True)
        self.to_tracker = self.push(self.spec.tracker_acks)
        self.to_orchestrator = self.push(self.endpoints.heartbeat, hwm=1000)
        self.viewer = self.pub(self.endpoints.viewer) if self.cfg.viewer.mode != "none" else None
        self.worker_socks: Dict[str, object] = {}
        self.retired: Set[str] = set()
        # parked workers asked for again, until the new process says hello: nothing is sent to them
        # meanwhile (the old process may still be saving its state at that address; the hello's
        # answer carries everything), and what the old one reports is not theirs
        self.reviving: Set[str] = set()
        self.described: Set[str] = set()  # workers whose cube was logged (once, not at each revival)
        self.pending: Dict[int, Set[str]] = {}  # keyframe id -> workers still spending its budget
        self.kf_msgs: Dict[int, KeyframeMsg] = {}  # the keyframe message of every keyframe held
        self.fresh: Set[int] = set()  # keyframes not yet sent to any worker (their budget is still to give)
        self.assigned: Dict[Tuple[int, str], int] = {}  # (keyframe, role) -> iterations owed on it
        self.told_nearest: Set[int] = set()  # maps whose "no cube saw it" line was said
        self.told_source: Set[Tuple[int, str]] = set()  # (map, what placed its keyframes) said in run.log
        self.use_depth = bool(self.cfg.mapping.use_depth)
        self.final_share: Dict[str, int] = {}  # role -> iterations of its final refinement
        self.worker_iterations: Dict[str, int] = {}  # role -> iterations it last reported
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
            cube = self.core.cube(wk[0], wk[1])
            self.send(self.to_orchestrator, WorkerRequestMsg(map_id=wk[0], subspace=key_id(wk[1]), cube=cube.to_dict()),
                      timeout_s=float("inf"))
            # connect-side PUSH: messages queue until the worker binds its address
            sock = self.push(self.endpoints.worker(wk[0], key_id(wk[1])), hwm=100000)
            self.worker_socks[role] = sock
            self.turns.add(role)
            if role in self.described:
                return sock
            self.described.add(role)
            c = cube.local_to_map(np.zeros((1, 3)))[0]
            self._log(f"map {wk[0]}: subspace {key_id(wk[1])}, a {cube.size:g} m cube (+ {cube.margin:g} m margin) "
                      f"centred at ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) in the map frame")
            self._publish_cube(wk)
        return sock

    def _publish_cube(self, wk: WorkerKey) -> None:
        """Tell the viewer where worker ``wk``'s network is (its box): when it starts, and again when a
        merge re-anchored its map."""
        if self.viewer is not None:
            self.publish(self.viewer, StatsMsg(role=self.role, values={
                "subspace": key_id(wk[1]), "map": int(wk[0]), "cube": json.dumps(self.core.cube(*wk).to_dict())}))

    def _to_worker(self, wk: WorkerKey, msg) -> None:
        if self._role(wk) in self.retired or self._role(wk) in self.reviving:
            return
        self.send(self._worker(wk), msg, timeout_s=float("inf"))

    def _log(self, line: str) -> None:
        """A line in run.log (through the orchestrator) and on stderr."""
        self.say(line)
        self.send(self.to_orchestrator, RunLogMsg(role=self.role, line=line), timeout_s=float("inf"))

    def _command(self, role: str, command: str, iterations: int = 0) -> None:
        sock = self.worker_socks.get(role)
        if sock is not None and role not in self.retired and role not in self.reviving:
            self.send(sock, WorkerControlMsg(command=command, iterations=iterations), timeout_s=float("inf"))

    def _keyframe_for(self, kf_id: int, wk: WorkerKey, iterations: int = 0) -> KeyframeMsg:
        """Keyframe ``kf_id`` as worker ``wk`` gets it: posed in its map's grid frame, with what it owes."""
        rec = self.core.keyframe(kf_id)
        base = self.kf_msgs[kf_id]
        return KeyframeMsg(keyframe_id=kf_id, map_id=rec.map_id, timestamp=rec.timestamp,
                           T_world_cam=self.core.cube(*wk).pose_to_grid(rec.T_world_cam),
                           images=base.images, intrinsics=base.intrinsics, iterations=iterations,
                           # camera-frame points: the grid frame does not move them (mapping.w_points)
                           map_points=base.map_points)

    def _budgets(self, routing: Routing) -> Dict[Tuple[int, WorkerKey], int]:
        """Iterations each live worker owes each fresh keyframe of ``routing.added``: the keyframe's
        budget split by its pixels in each cube (only over the workers it goes to); and each
        backfilled one, its pixels' part of a budget in the cube placed after it."""
        by_kf: Dict[int, List[WorkerKey]] = {}
        for wk, ids in routing.added.items():
            for k in ids:
                if k in self.fresh and self._role(wk) not in self.retired:
                    by_kf.setdefault(k, []).append(wk)
        out = {}
        per_kf = self.cfg.runtime.iterations_per_keyframe
        for k, wks in by_kf.items():
            shares = self.core.keyframe(k).shares
            split = budget_split(per_kf, {wk: shares.get(wk[1], 0.0) for wk in wks})
            out.update({(k, wk): n for wk, n in split.items()})
        for wk, ids in routing.backfilled.items():
            if self._role(wk) in self.retired:
                continue
            for k in ids:
                out.setdefault((k, wk), backfill_budget(per_kf, self.core.keyframe(k).shares.get(wk[1], 0.0)))
        return out

    def _relearn_budgets(self, routing: Routing) -> Dict[Tuple[int, WorkerKey], int]:
        """Iterations each live worker owes again on the keyframes a pose update moved in its frame
        (``routing.moved``): their pixels' part of ``runtime.iterations_per_moved_keyframe``; none
        on a keyframe whose budget there is still owed (it is learnt at its new pose anyway)."""
        per = self.cfg.runtime.iterations_per_moved_keyframe
        out: Dict[Tuple[int, WorkerKey], int] = {}
        if per <= 0:
            return out
        for wk, ids in routing.moved.items():
            role = self._role(wk)
            if role in self.retired:
                continue
            for k in ids:
                if (k, role) not in self.assigned:
                    out[(k, wk)] = backfill_budget(per, self.core.keyframe(k).shares.get(wk[1], 0.0))
        return out

    def _route(self, routing: Routing, new_kf: Optional[int] = None) -> None:
        """Send what ``routing`` says to the workers; ``new_kf``: the keyframe the tracker just gave
        (lossless: acknowledged once every live worker spent its share on it)."""
        for wk in routing.start_workers:
            self._worker(wk)
        for k in routing.nearest:
            m = self.core.keyframe(k).map_id
            if m not in self.told_nearest:
                self.told_nearest.add(m)
                self._log(f"map {m}: keyframe {k} sees nothing inside any subspace: it goes to the nearest one "
                          "(said once per map)")
        for wk, ids in sorted(routing.backfilled.items()):
            self._log(f"map {wk[0]}: subspace {key_id(wk[1])} placed after {len(ids)} keyframes that see it: "
                      "they go to it too")
        budgets = self._budgets(routing)
        relearn = self._relearn_budgets(routing)
        for (k, wk), n in list(budgets.items()) + list(relearn.items()):
            self.assigned[(k, self._role(wk))] = n
            self.turns.owe(self._role(wk), n)
        for wk in sorted({wk for _, wk in relearn}):
            ks = [k for k, w in relearn if w == wk]
            self._log(f"pose update: {len(ks)} keyframe(s) of {self._role(wk)} moved in its frame: "
                      f"{sum(relearn[(k, wk)] for k in ks)} iterations owed on them again")
        # turns first: a worker must know whether it trains before the keyframe it trains on arrives
        self._take_turns()
        for wk, ids in sorted(routing.removed.items()):
            self._to_worker(wk, KeyframeRemovedMsg(keyframe_ids=ids, map_id=wk[0]))
        for wk, T in sorted(routing.reanchored.items()):
            self._reanchored(wk, T)
        for wk, ids in sorted(routing.updated.items()):
            cube = self.core.cube(*wk)
            self._to_worker(wk, PoseUpdatesMsg(map_id=wk[0], poses={
                k: cube.pose_to_grid(self.core.keyframe(k).T_world_cam) for k in ids},
                iterations={k: relearn[(k, wk)] for k in ids if (k, wk) in relearn}))
        for wk, ids in sorted(routing.added.items()):
            for k in ids:
                self._to_worker(wk, self._keyframe_for(k, wk, budgets.get((k, wk), 0)))
        self.fresh -= {k for ids in routing.added.values() for k in ids}
        if new_kf is not None and not self.realtime:
            owing = {self._role(wk) for (k, wk), n in budgets.items() if k == new_kf and n > 0}
            if owing and new_kf not in routing.deferred:
                self.pending[new_kf] = owing
            else:
                # waiting for its map's grid (its budget is given when the grid is placed), or no live
                # worker owes it anything: the tracker need not wait
                self._ack([new_kf])

    def _send_cube(self, wk: WorkerKey) -> None:
        """``wk``'s cube moved (a merge, or a pose update that moved its keyframes together): a live
        worker takes it now, a parked or reviving one gets it in its start spec; the viewer its box
        (a worker not started yet has none)."""
        self._to_worker(wk, AssignMsg(map_id=wk[0], subspace=key_id(wk[1]), keyframe_ids=self.core.keyframes_of(*wk),
                                      cube=self.core.cube(*wk).to_dict()))
        if self._role(wk) in self.described:
            self._publish_cube(wk)

    def _reanchored(self, wk: WorkerKey, T_new_old: np.ndarray) -> None:
        """A pose update moved ``wk``'s cube with its keyframes by ``T_new_old``: sent and logged."""
        self._send_cube(wk)
        angle = float(rotation_angle_deg(T_new_old[:3, :3]))
        centre = self.core.cube(*wk).local_to_map(np.zeros((1, 3)))[0]
        before = transform_points(invert_T(T_new_old), centre[None])[0]
        self._log(f"pose update: {self._role(wk)} moved with its keyframes: its centre by "
                  f"{np.linalg.norm(centre - before) * 100:.1f} cm, {angle:.2f} deg")

    def _take_turns(self) -> None:
        to_park, to_unpark = self.turns.turns()
        for r in to_park:
            self._command(r, "park")
        for r in to_unpark:
            self._command(r, "unpark")

    def _ack(self, ids: List[int]) -> None:
        for k in ids:
            self.pending.pop(k, None)
        self.send(self.to_tracker, KeyframeAckMsg(keyframe_ids=ids, role=self.role), timeout_s=float("inf"))

    def _revive(self, wk: WorkerKey) -> None:
        """Ask for a parked worker again; it is fed from its hello on (``reviving``)."""
        role = self._role(wk)
        self.retired.discard(role)
        if role not in self.worker_socks:  # parked before it ever started
            self._worker(wk)
            return
        self.reviving.add(role)
        self.turns.add(role)
        self.send(self.to_orchestrator, WorkerRequestMsg(map_id=wk[0], subspace=key_id(wk[1]),
                                                         cube=self.core.cube(*wk).to_dict()), timeout_s=float("inf"))

    def _merge(self, msg: MapEventMsg) -> None:
        """Map ``from_map`` was welded into ``map_id``: its grid and networks re-anchored by the rigid
        transform of its keyframes (each worker gets its moved cube), the merged keyframes' poses
        sent, and the surviving map active (its parked workers resume)."""
        self._route(self.core.place_pending())
        res = self.core.merge_maps(msg.from_map, msg.map_id, msg.poses)
        self._retire(res.change.stop_workers)
        for wk in res.change.start_workers:
            self._revive(wk)
        for wk in sorted(res.rigid):
            self._send_cube(wk)
        self._route(res.routing)
        t = res.T_new_old[:3, 3]
        angle = float(rotation_angle_deg(res.T_new_old[:3, :3]))
        moved = [self._role(wk) for wk, r in sorted(res.rigid.items()) if r]
        other = [self._role(wk) for wk, r in sorted(res.rigid.items()) if not r]
        self._log(f"map {msg.from_map} merged into map {msg.map_id} at frame {msg.frame_index}: {res.keyframes} "
                  f"keyframes moved, by {np.linalg.norm(t):.2f} m and {angle:.1f} deg; re-anchored: "
                  f"{', '.join(moved) or 'none'}" + (f"; moved otherwise, taking new poses: {', '.join(other)}"
                                                     if other else ""))
        if self.viewer is not None:
            self.publish(self.viewer, MapEventMsg(event=msg.event, map_id=msg.map_id, frame_index=msg.frame_index,
                                                  detail=msg.detail, from_map=msg.from_map))

    def _retire(self, wks) -> None:
        roles = []
        for wk in wks:
            role = self._role(wk)
            if role in self.retired:
                continue
            self._command(role, "retire")
            self.retired.add(role)
            self.turns.retire(role)
            self._release(role)
            roles.append(role)
        if roles:
            self.send(self.to_orchestrator, WorkerParkedMsg(roles=roles), timeout_s=float("inf"))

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
        if isinstance(msg, MapEventMsg) and msg.event is MapEventKind.MAP_MERGE:
            self._merge(msg)
        elif isinstance(msg, MapEventMsg):
            if msg.event in (MapEventKind.NEW_MAP, MapEventKind.MAP_RETURN):
                self._route(self.core.place_pending())  # the parked map's waiting keyframes get their grid
            change = self.core.on_map_event(MapEvent(kind=msg.event, map_id=msg.map_id, frame_index=msg.frame_index,
                                                     detail=msg.detail))
            parked = [self._role(wk) for wk in change.stop_workers if self._role(wk) not in self.retired]
            self._retire(change.stop_workers + change.discard_workers)
            if parked:
                self._log(f"map {change.previous_active} non-active at frame {msg.frame_index}: "
                          f"{len(parked)} worker(s) save their state and stop: {', '.join(parked)}")
            for wk in change.start_workers:  # a parked map active again: its workers resume from checkpoints
                self._revive(wk)
            if change.start_workers:
                self._log(f"map {change.active} active again at frame {msg.frame_index}: "
                          f"{len(change.start_workers)} worker(s) resume from their checkpoints: "
                          + ", ".join(self._role(wk) for wk in change.start_workers))
            if change.removed_keyframes:
                for k in change.removed_keyframes:
                    self.kf_msgs.pop(k, None)
            if self.viewer is not None:
                self.publish(self.viewer, MapEventMsg(event=msg.event, map_id=msg.map_id,
                                                      frame_index=msg.frame_index, detail=msg.detail))
        elif isinstance(msg, KeyframeMsg):
            intr = Intrinsics.from_dict(msg.intrinsics)
            self.kf_msgs[msg.keyframe_id] = msg
            self.fresh.add(msg.keyframe_id)
            # mapping without depth: the keyframe's depth is never read; its map points, if any, place it
            depth = keyframe_arrays(msg.images)["depth"] if self.use_depth else None
            points = to_array(msg.map_points) if msg.map_points is not None else None
            routing = self.core.add_keyframe(msg.keyframe_id, msg.map_id, msg.timestamp, msg.T_world_cam, intr,
                                             depth=depth, images=msg.images, points_cam=points)
            self._say_source(msg.map_id, msg.keyframe_id)
            self._route(routing, new_kf=msg.keyframe_id)
        elif isinstance(msg, PoseUpdatesMsg):
            self._route(self.core.update_poses(msg.poses))
        elif isinstance(msg, KeyframeRemovedMsg):
            routing = self.core.remove_keyframes(msg.keyframe_ids)
            for k in msg.keyframe_ids:
                self.kf_msgs.pop(k, None)
                self.fresh.discard(k)
            self._route(routing)
        elif isinstance(msg, EndOfStreamMsg):
            self._route(self.core.end_of_stream())  # grids still waiting, surface outside every cube
            self.ended = True
            live = [wk for wk in self.core.workers() if self._role(wk) not in self.retired]
            self.finishing = {self._role(wk) for wk in live}
            # the final refinement reaches every network, in proportion to its keyframes, and
            # evens out the iterations per keyframe that the run left them
            split = final_split(self.cfg.runtime.final_iterations,
                                {self._role(wk): len(self.core.keyframes_of(*wk)) for wk in live},
                                self.worker_iterations, self.cfg.runtime.final_balance)
            self.final_share = split
            for r, n in sorted(split.items()):
                self.turns.owe(r, n)
                self._command(r, "finish", n)
            self._take_turns()
            self._log(
                f"end of stream: {len(self.core)} keyframes in {len(self.worker_socks)} subspace(s); final "
                f"refinement of {len(live)} worker(s): " + ", ".join(f"{r} {n}" for r, n in sorted(split.items()))
            )

    def _say_source(self, map_id: int, kf_id: int) -> None:
        """run.log, once per map and kind: what a depth-free keyframe's subspaces were found from."""
        source = self.core.keyframe(kf_id).source
        if source == "depth" or (map_id, source) in self.told_source:
            return
        self.told_source.add((map_id, source))
        why = "mapping.use_depth is false" if not self.use_depth else "it has no valid depth"
        if source == "map points":
            self._log(f"map {map_id}: keyframe {kf_id} is placed in subspaces by the tracker's map points it saw "
                      f"({why}); said once per map")
        else:
            self._log(f"map {map_id}: keyframe {kf_id} is placed in subspaces by its frustum up to keyframes.far = "
                      f"{self.cfg.keyframes.far:g} ({why}, and the tracker gives no map points); said once per map")

    # --- worker messages -------------------------------------------------------------------------
    def _on_worker(self, msg) -> None:
        if isinstance(msg, WorkerHelloMsg):
            wk = (msg.map_id, parse_key_id(msg.subspace))
            held = set(msg.keyframe_ids)
            ids = self.core.keyframes_of(wk[0], wk[1])
            sock = self._worker(wk)
            role = msg.role
            self.reviving.discard(role)
            if role in self.retired:
                # restarted (after a crash) before the orchestrator knew its map was parked: it stops
                # again (its checkpoint on disk is its state; it got no keyframe to change it)
                self.send(self.worker_socks[role], WorkerControlMsg(command="retire"), timeout_s=float("inf"))
                return
            for k in ids:
                # a budget it had not finished is owed again (one it finished was acknowledged)
                owes = self.assigned.get((k, role), 0) if role in self.pending.get(k, ()) else 0
                self.send(sock, self._keyframe_for(k, wk, owes), timeout_s=float("inf"))
            self.send(sock, AssignMsg(map_id=wk[0], subspace=msg.subspace, keyframe_ids=ids,
                                      removed=sorted(held - set(ids)), full=True,
                                      center=self.core.cube(*wk).center), timeout_s=float("inf"))
            if role not in self.turns.training:
                self._command(role, "park")
            if self.ended and role in self.finishing and role not in self.finished:
                # restarted during the final phase: it runs its share again
                self._command(role, "finish", self.final_share.get(role, 0))
        elif getattr(msg, "role", None) in self.reviving:
            return  # the parked process's last words (its retirement's acks and done): not the new one's
        elif isinstance(msg, KeyframeAckMsg):
            if msg.iterations >= 0:
                self.worker_iterations[msg.role] = msg.iterations
            done = []
            for k in msg.keyframe_ids:
                self.turns.paid(msg.role, self.assigned.pop((k, msg.role), 0))
                roles = self.pending.get(k)
                if roles is not None:
                    roles.discard(msg.role)
                    if not roles:
                        done.append(k)
            if done:
                self._ack(done)
            self._take_turns()
        elif isinstance(msg, DoneMsg):
            if msg.role in self.finishing and msg.role not in self.finished:
                self.finished.add(msg.role)
                self.turns.settle(msg.role)
                self._take_turns()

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
