"""Conversions between the pure cores' types and messages (frames, tracking outputs)."""

from __future__ import annotations

from typing import Callable, List, Optional

from semslam.data.frame import RGBDFrame
from semslam.ipc.arrays import SegmentCache, to_array
from semslam.ipc.messages import FrameMsg, KeyframeRemovedMsg, MapEventMsg, Message, PoseUpdatesMsg, TrackMsg
from semslam.ipc.shm import FrameRing
from semslam.tracking.base import TrackingOutput

#: the image planes a frame and its message carry (labels optional)
FRAME_ARRAYS = ("rgb", "depth", "semantic", "instance")


def frame_to_message(
    frame: RGBDFrame,
    ring: Optional[FrameRing] = None,
    should_stop: Optional[Callable[[], bool]] = None,
) -> Optional[FrameMsg]:
    """A ``FrameMsg`` for ``frame``: written into ``ring`` (references) or, without a ring, inline.

    Returns None when the ring writer was asked to stop while waiting for a free slot.
    """
    arrays = {k: getattr(frame, k) for k in FRAME_ARRAYS}
    slot = None
    if ring is not None:
        slot = ring.write(frame, should_stop=should_stop)
        if slot is None:
            return None
        arrays = ring.array_refs(slot)  # the label planes only where the frame has them
    planes = {k: arrays.get(k) for k in FRAME_ARRAYS}
    return FrameMsg(index=frame.index, timestamp=frame.timestamp, T_world_cam=frame.T_world_cam, slot=slot, **planes)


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
        arrays = {k: to_array(getattr(msg, k), cache) for k in FRAME_ARRAYS if getattr(msg, k) is not None}
    planes = {k: arrays.get(k) for k in FRAME_ARRAYS}
    return RGBDFrame(index=msg.index, timestamp=msg.timestamp, T_world_cam=msg.T_world_cam, **planes)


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
