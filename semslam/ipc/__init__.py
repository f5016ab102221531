"""Transport: message schemas, msgpack codec, shared-memory rings and stores, node base class.

- ``messages``: one dataclass per message kind; ``codec``: ``encode``/``decode``.
- ``arrays``: ``ArrayRef`` / ``InlineArray`` and ``to_array``; ``segment``: POSIX shm segments, sweeping.
- ``shm``: ``FrameRing`` (frames, with generations); ``keyframe_store``: ``KeyframeStore``.
- ``convert``: frames and tracking outputs to and from messages.
- ``endpoints``: ``Endpoints``; ``node``: ``Node``, ``run_node``; ``control``: ``ControlHub``
  (the orchestrator's end); ``config``: ``TransportConfig``; ``errors``: the transport's errors.
"""
