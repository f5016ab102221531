"""Conversions between the pure cores' types and messages (frames, tracking outputs)."""

from __future__ import annotations

from typing import Callable, List, Optional

from semslam.data.frame import RGBDFrame
from semslam.ipc.arrays import SegmentCache, to_array
from semslam.ipc.messages import FrameMsg, KeyframeRemovedMsg, MapEventMsg, Message, PoseUpdatesMsg, TrackMsg
from semslam.ipc.shm import FrameRing
from semslam.tracking.base import TrackingOutput


def frame_to_message(
    frame: RGBDFrame,
    ring: Optional[FrameRing] = None,
    should_stop: Optional[Callable[[], bool]] = None,
) -> Optional[FrameMsg]:
    """A ``FrameMsg`` for ``frame``: written into ``ring`` (references) or, without a ring, inline.

    Returns None when the ring writer was asked to stop while waiting for a free slot.
    """
    if ring is None:
        return FrameMsg(
            index=frame.index,
            timestamp=frame.timestamp,
            rgb=frame.rgb,
            depth=frame.depth,
            semantic=frame.semantic,
            instance=frame.instance,
            T_world_cam=frame.T_world_cam,
        )
    slot = ring.write(frame, should_stop=should_stop)
    if slot is None:
        return None
    refs = ring.array_refs(slot)
    return FrameMsg(
        index=frame.index,
        timestamp=frame.timestamp,
        rgb=refs["rgb"],
        depth=refs["depth"],
        semantic=refs.get("semantic"),
        instance=refs.get("instance"),
        T_world_cam=frame.T_world_cam,
        slot=slot,
    )


def frame_from_message(
    msg: FrameMsg, ring: Optional[FrameRing] = None, cache: Optional[SegmentCache] = None, ack: bool = True
) -> RGBDFrame:
    """The ``RGBDFrame`` a ``FrameMsg`` describes (private copies of its arrays).

    With ``ring`` (attached by the reader) and a slot reference, reads the slot in one checked
    copy and, if ``ack``, releases it to the writer. Raises ``StaleSlotError`` when the frame was
    overwritten before it was read (realtime ring policy: the reader fell behind).
    """
    if ring is not None and msg.slot is not None:
        arrays = ring.read(msg.slot, ack=ack)
    else:
        arrays = {
            k: (None if v is None else to_array(v, cache))
            for k, v in (("rgb", msg.rgb), ("depth", msg.depth), ("semantic", msg.semantic), ("instance", msg.instance))
        }
    return RGBDFrame(
        index=msg.index,
        timestamp=msg.timestamp,
        rgb=arrays["rgb"],
        depth=arrays["depth"],
        semantic=arrays.get("semantic"),
        instance=arrays.get("instance"),
        T_world_cam=msg.T_world_cam,
    )


def tracking_messages(out: TrackingOutput) -> List[Message]:
    """The messages a tracker node sends for one ``TrackingOutput``, in the order to apply them:
    map events, removed keyframes, pose updates, then the frame's ``track`` message.

    (The ``keyframe`` message needs the images and intrinsics, so the node builds it.)
    ``pose_updates`` may name keyframes of any map; they are sent with the active ``map_id``.
    """
    msgs: List[Message] = [MapEventMsg(e.kind, e.map_id, e.frame_index, e.detail) for e in out.events]
    if out.removed_keyframes:
        msgs.append(KeyframeRemovedMsg(list(out.removed_keyframes), out.map_id))
    if out.pose_updates:
        msgs.append(PoseUpdatesMsg(out.map_id, dict(out.pose_updates)))
    msgs.append(TrackMsg(out.frame_index, out.timestamp, out.state, out.map_id, out.T_world_cam, out.keyframe_id))
    return msgs
