"""Transport: message schemas, msgpack codec, shared-memory rings and stores, node base class.

- ``messages``: one dataclass per message kind; ``codec``: ``encode``/``decode``.
- ``arrays``: ``ArrayRef`` / ``InlineArray`` and ``to_array``; ``segment``: POSIX shm segments, sweeping.
- ``shm``: ``FrameRing`` (frames, with generations); ``keyframe_store``: ``KeyframeStore``.
- ``endpoints``: ``Endpoints``; ``node``: ``Node``, ``run_node``; ``config``: ``TransportConfig``.
"""
