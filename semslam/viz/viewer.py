"""The rerun logger: one ``Viewer`` per process, on its own ``rr.RecordingStream``.

Modes (``ViewerConfig.mode``):

- ``save``: write ``recording.rrd`` (the path the caller gives); headless, the default.
- ``spawn``: start the native rerun viewer (needs a display) on ``bind:grpc_port`` and stream to it;
  like ``rr.spawn`` it reuses a viewer already listening there and leaves the window open after
  the run (its own session, so a Ctrl-C in the terminal does not close it). ``rr.spawn`` itself is
  not used because its viewer listens on 0.0.0.0.
- ``connect``: stream to a running viewer or server at ``ViewerConfig.url``.
- ``serve``: host a gRPC server on ``bind:grpc_port`` (in this process) and, with ``web_viewer``,
  the web viewer on ``bind:web_port``; both bind loopback unless told otherwise. rerun-sdk 0.41's
  ``rr.serve_grpc`` / ``rr.serve_web_viewer`` take no address and listen on 0.0.0.0, so the gRPC
  server is set up through ``rr.GrpcServerSink(bind_ip=...)`` and the web viewer is rerun's own CLI
  binary (``rerun --serve-web --bind ...``, the one bundled in ``rerun_cli``; started directly, not
  through a wrapper script, so that stopping it stops the server) run as a child that also dies
  with this process.
- ``none``: every call is a no-op (rerun is not touched).

A viewer that dies or never answers does not stop the caller: logging never raises for it, and
``close`` reports a failed final flush as a warning instead of raising.

Every ``log_*`` call sets its own timelines after clearing the stream's time, so one kind of data
never inherits another's time: camera, map and run state on ``frame``; a worker's previews and
statistics on ``iteration`` and, when the caller gives the newest frame, on ``frame`` as well (the
timeline the layout opens on).

The layout (``semslam.viz.blueprint``) is sent once, when the first frame with a pose and depth
arrives: its 3D view's eye frames what that frame sees and ``world``'s up is estimated from its
depth (``semslam.viz.framing``); without depth within ``LAYOUT_WAIT_FRAMES`` frames, or at
``close``, it goes with what is known (the first pose, the first camera's up). Rows are batched into chunks
(``ChunkBatcherConfig``: a ``save`` recording flushes every ``SAVE_FLUSH_S`` s, a live sink every
``LIVE_FLUSH_S`` s), and ``close`` compacts a saved recording with ``rerun rrd optimize``, so the
file holds few large chunks and opens in seconds.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import warnings
from dataclasses import replace
from datetime import timedelta
from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence, Union

import numpy as np
import rerun as rr

from semslam.geometry import Intrinsics
from semslam.geometry.se3 import rot_to_quat
from semslam.keyframes.atlas import WorkerKey, merged_root
from semslam.keyframes.cube import Cube
from semslam.keyframes.subspace import SubspaceKey, key_id
from semslam.viz import paths
from semslam.viz.blueprint import PREVIEW_CHANNELS, build_blueprint
from semslam.viz.config import ViewerConfig
from semslam.viz.framing import UpEstimate, estimate_up, initial_eye
from semslam.viz.recording import ViewerError, compact_recording, rerun_cli_binary

_DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
#: batching: a saved recording flushes its rows into chunks this often (seconds); a live sink more often
SAVE_FLUSH_S = 10.0
LIVE_FLUSH_S = 1.0
#: a chunk is flushed early once it holds this many bytes
FLUSH_BYTES = 8 * 1024 * 1024
#: JPEG quality of the camera's RGB images
JPEG_QUALITY = 85
#: the layout waits this many frames for a frame with a pose and depth, then goes without depth
LAYOUT_WAIT_FRAMES = 30
#: child entity of each preview tile: its labelled outline
PREVIEW_LABEL = "tile"
#: colours of maps (active map first shade), cycled by map id
_MAP_COLOURS = np.array([[230, 25, 75], [0, 130, 200], [60, 180, 75], [245, 130, 48], [145, 30, 180],
                         [70, 240, 240], [240, 50, 230], [128, 128, 0]], dtype=np.uint8)


#: colours of the networks' plot series, in the order they first report
_SERIES_COLOURS = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                            [140, 86, 75], [227, 119, 194], [127, 127, 127]], dtype=np.uint8)


def _map_colour(map_id: int) -> np.ndarray:
    return _MAP_COLOURS[int(map_id) % len(_MAP_COLOURS)]


def _port_open(host: str, port: int) -> bool:
    """True when something accepts TCP connections on ``host:port`` (``0.0.0.0`` = loopback)."""
    host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _load_prctl():
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux
        return None


# resolved once here: the child between fork and exec must not dlopen (other threads may hold its lock)
_PRCTL = _load_prctl()
_PR_SET_PDEATHSIG = 1


def _port_free(host: str, port: int) -> bool:
    """True when a TCP server could bind ``host:port`` now."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    # Linux: the web-viewer child gets SIGTERM when the thread that started it dies (even by SIGKILL)
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)


class Viewer:
    """Logs SLAM state to rerun (see the module docstring for the modes and entity paths)."""

    def __init__(self, config: Optional[ViewerConfig] = None, *, recording_path: Union[str, Path, None] = None,
                 application_id: str = "semslam", recording_id: Optional[str] = None, batching: bool = True) -> None:
        """Open the sink of ``config.mode``. ``recording_path`` is required by ``save`` (the .rrd).
        ``batching=False`` writes every row as its own chunk (the reference the tests compare with)."""
        self.config = config or ViewerConfig()
        self.mode = self.config.mode
        self.urls: Dict[str, str] = {}  # what a user opens: "grpc", "web"
        self._web: Optional[subprocess.Popen] = None
        self._tiles: Dict[WorkerKey, int] = {}  # preview tile y offset of each worker
        self._next_tile_y = 0
        self._pinhole: Optional[tuple] = None  # the last Pinhole logged (K, width, height)
        self._up: Optional[np.ndarray] = None  # world's up, once logged
        self._layout_sent = False
        self._first_frame: Optional[int] = None  # the first frame index logged
        self._first_pose: Optional[np.ndarray] = None  # T_world_cam of the first pose
        self._pose: Optional[tuple] = None  # (frame index, T_world_cam) of the newest pose while the layout waits
        self.up_estimate: Optional[UpEstimate] = None  # how the up axis was found (None: not yet, or given)
        self._series: set = set()  # workers whose plot series got their colour
        self._closed = False
        self.recording_path: Optional[Path] = None
        self.compact_seconds: Optional[float] = None
        self.rec: Optional[rr.RecordingStream] = None
        if self.mode == "none":
            return
        flush_s = SAVE_FLUSH_S if self.mode == "save" else LIVE_FLUSH_S
        batcher = (rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=flush_s), flush_num_bytes=FLUSH_BYTES)
                   if batching else rr.ChunkBatcherConfig(flush_num_rows=1))
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id, batcher_config=batcher)
        cfg = self.config
        if self.mode == "save":
            if recording_path is None:
                raise ValueError("viewer mode 'save' needs recording_path")
            path = Path(recording_path)
            if not path.parent.is_dir():
                raise ViewerError(f"viewer: folder of the recording does not exist: {path.parent}")
            self.rec.save(path)
            self.recording_path = path
            self.urls["file"] = str(path)
        elif self.mode == "connect":
            url = cfg.url or _DEFAULT_CONNECT_URL
            self.rec.connect_grpc(url)
            self.urls["grpc"] = url
        elif self.mode == "spawn":
            self._spawn()
        elif self.mode == "serve":
            self._serve()
        else:  # ViewerConfig validates the mode; a hand-built one may not
            raise ValueError(f"unknown viewer mode {self.mode!r}")

    # -- lifecycle ------------------------------------------------------------------------------------

    def _grpc_url(self) -> str:
        cfg = self.config
        host = "127.0.0.1" if cfg.bind in ("0.0.0.0", "::") else cfg.bind
        if ":" in host:
            host = f"[{host}]"
        return f"rerun+http://{host}:{cfg.grpc_port}/proxy"

    def _spawn(self) -> None:
        cfg = self.config
        url = self._grpc_url()
        if not _port_open(cfg.bind, cfg.grpc_port):
            has_display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            if sys.platform.startswith("linux") and not has_display:
                raise ViewerError("viewer: mode 'spawn' needs a display (DISPLAY or WAYLAND_DISPLAY is unset); "
                                  "use 'save', 'serve' or 'connect'")
            cmd = [str(rerun_cli_binary()), "--bind", cfg.bind, "--port", str(cfg.grpc_port), "--expect-data-soon"]
            try:
                subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 start_new_session=True)
            except OSError as e:
                raise ViewerError(f"viewer: cannot start the rerun viewer: {e}") from None
        # the gRPC client retries until the viewer listens, buffering meanwhile
        self.rec.connect_grpc(url)
        self.urls["grpc"] = url

    def _serve(self) -> None:
        cfg = self.config
        # rerun only logs an error when the port is taken; check first so the user gets one line
        for what, port in (("gRPC", cfg.grpc_port), ("web viewer", cfg.web_port if cfg.web_viewer else None)):
            if port is not None and not _port_free(cfg.bind, port):
                raise ViewerError(f"viewer: cannot serve {what} on {cfg.bind}:{port}: the port is in use")
        try:
            sink = rr.GrpcServerSink(bind_ip=cfg.bind, port=cfg.grpc_port, server_memory_limit=cfg.memory_limit)
            self.rec.set_sinks(sink)
        except Exception as e:  # rerun raises a plain RuntimeError when the port is taken
            raise ViewerError(f"viewer: cannot serve gRPC on {cfg.bind}:{cfg.grpc_port}: {e}") from None
        grpc_url = self._grpc_url()
        self.urls["grpc"] = grpc_url
        if cfg.web_viewer:
            cmd = [str(rerun_cli_binary()), "--serve-web", "--bind", cfg.bind,
                   "--web-viewer-port", str(cfg.web_port), grpc_url]
            try:
                self._web = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                             stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)
            except OSError as e:
                raise ViewerError(f"viewer: cannot start the rerun web viewer: {e}") from None
            web_host = grpc_url.split("//", 1)[1].rsplit(":", 1)[0]
            self.urls["web"] = f"http://{web_host}:{cfg.web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"

    @property
    def enabled(self) -> bool:
        return self.rec is not None and not self._closed

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Push everything logged so far to the sink; False (and a warning) when the sink does not
        take it in ``timeout_s`` (a dead or unreachable viewer)."""
        if not self.enabled:
            return True
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as e:  # rerun's gRPC client gives up on an unreachable viewer
            warnings.warn(f"viewer: flush failed: {e}", RuntimeWarning, stacklevel=2)
            return False
        return True

    def close(self, compact: bool = True) -> None:
        """Flush, close the sink (the .rrd is complete after this), compact a saved recording (unless
        ``compact`` is False) and stop the web viewer. Idempotent."""
        if self._closed:
            return
        if self.rec is not None:
            try:
                if not self._layout_sent:  # no frame with a pose and depth came
                    self._send_layout(self._first_pose, None)
                self.flush(timeout_s=1.0)
            finally:
                self.rec.disconnect()
        self._closed = True
        if compact and self.recording_path is not None and self.recording_path.is_file():
            t0 = time.monotonic()
            if compact_recording(self.recording_path):
                self.compact_seconds = time.monotonic() - t0
        if self._web is not None:
            self._web.terminate()
            try:
                self._web.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._web.kill()
                self._web.wait()
            self._web = None

    def __enter__(self) -> "Viewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- logging -------------------------------------------------------------------------------------

    def _at_frame(self, frame_index: int, timestamp: Optional[float] = None) -> None:
        self.rec.reset_time()
        self.rec.set_time(paths.FRAME_TIMELINE, sequence=int(frame_index))
        if timestamp is not None:
            self.rec.set_time("time", duration=float(timestamp))

    def _at_iteration(self, iteration: int, frame_index: Optional[int] = None) -> None:
        self.rec.reset_time()
        self.rec.set_time(paths.ITERATION_TIMELINE, sequence=int(iteration))
        if frame_index is not None:  # also on ``frame``, the timeline the layout opens on
            self.rec.set_time(paths.FRAME_TIMELINE, sequence=int(frame_index))

    def _stride(self, image: np.ndarray) -> np.ndarray:
        s = self.config.image_stride
        return image[::s, ::s] if s > 1 else image

    def log_classes(self, colours: np.ndarray, names: Optional[Sequence[str]] = None) -> None:
        """Semantic classes as an annotation context (static): ``colours: (C, 3) uint8`` for ids
        ``0..C-1`` (e.g. ``Palette.colours``), optional ``names`` (one per id)."""
        if not self.enabled:
            return
        colours = np.asarray(colours, dtype=np.uint8)
        if colours.ndim != 2 or colours.shape[1] != 3:
            raise ValueError(f"class colours must be (C, 3), got {colours.shape}")
        if names is not None and len(names) != len(colours):
            raise ValueError(f"{len(colours)} class colours but {len(names)} names")
        infos = [rr.AnnotationInfo(id=i, label=(names[i] if names is not None else str(i)),
                                   color=tuple(int(c) for c in colours[i])) for i in range(len(colours))]
        context = rr.AnnotationContext(infos)
        for root in (paths.WORLD, paths.MAPPER):
            self.rec.log(root, context, static=True)

    def log_up_axis(self, up: Sequence[float]) -> None:
        """``world``'s ViewCoordinates (static, right-handed) with the world axis nearest ``up: (3,)``
        as up; the layout's eye keeps ``up`` itself as its up, so the floor is level in the 3D view
        even when ``up`` is no world axis (an ORB-SLAM3 map: its first camera's frame). Called once,
        before the first frame (a dataset's known up), or by ``log_frame`` with the up estimated from
        the first frame's depth (``framing.estimate_up``: the floor's normal, else the first camera's
        -y)."""
        if not self.enabled:
            return
        self._up = np.asarray(up, np.float64).reshape(3)
        self.rec.log(paths.WORLD, view_coordinates_for_up(self._up), static=True)

    def _send_layout(self, T_world_cam: Optional[np.ndarray], depth: Optional[np.ndarray],
                     intrinsics: Optional[Intrinsics] = None) -> None:
        """The run's one layout, with the eye and up from the first pose and its depth (when given)."""
        self._layout_sent = True
        eye = floor = None
        if T_world_cam is not None:
            if self._up is None:
                self.up_estimate = estimate_up(depth, intrinsics, T_world_cam)
                self.log_up_axis(self.up_estimate.up)
                floor = self.up_estimate.floor
            eye = initial_eye(T_world_cam, self._up, depth, intrinsics)
        self.rec.send_blueprint(build_blueprint(eye, floor), make_active=True, make_default=True)

    def _layout_at(self, frame_index: int, intrinsics: Intrinsics, depth: Optional[np.ndarray]) -> None:
        """Send the layout at the first frame with a pose and depth, or ``LAYOUT_WAIT_FRAMES``
        frames after the first one without."""
        if self._first_frame is None:
            self._first_frame = int(frame_index)
        pose = self._pose
        if pose is not None and depth is not None and pose[0] == int(frame_index):
            self._send_layout(pose[1], depth, intrinsics)
        elif int(frame_index) - self._first_frame >= LAYOUT_WAIT_FRAMES:
            self._send_layout(self._first_pose, None)

    def log_frame(self, frame_index: int, intrinsics: Intrinsics, T_world_cam: Optional[np.ndarray] = None, *,
                  rgb: Optional[np.ndarray] = None, depth: Optional[np.ndarray] = None,
                  semantic: Optional[np.ndarray] = None, timestamp: Optional[float] = None) -> None:
        """One frame on the ``frame`` timeline: the camera pose (``(4, 4)`` T_world_cam, skipped when
        None: tracking lost or logged already) with its Pinhole, and ``rgb: (H, W, 3) uint8``,
        ``depth: (H, W)`` metres, ``semantic: (H, W)`` class ids, each when given.

        The Pinhole always has the resolution of the images logged under it: ``intrinsics`` is scaled
        to the images' size when they differ (and by ``image_stride``); it is logged only when it
        changes, so a run at one resolution has one Pinhole."""
        if not self.enabled:
            return
        self._at_frame(frame_index, timestamp)
        if T_world_cam is not None:
            T = np.asarray(T_world_cam, dtype=np.float64)
            if self._first_pose is None:
                self._first_pose = T
            if not self._layout_sent:
                self._pose = (int(frame_index), T)
            self.rec.log(paths.CAMERA, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        images = [a for a in (rgb, depth, semantic) if a is not None]
        intr = intrinsics
        if images:
            h, w = np.asarray(images[0]).shape[:2]
            if (w, h) != (intrinsics.width, intrinsics.height):
                intr = intrinsics.scaled(w / intrinsics.width)
                if (intr.width, intr.height) != (w, h):  # resized unevenly: scale each axis (never raise here)
                    sx, sy = w / intrinsics.width, h / intrinsics.height
                    intr = replace(intrinsics, fx=intrinsics.fx * sx, fy=intrinsics.fy * sy,
                                   cx=(intrinsics.cx + 0.5) * sx - 0.5, cy=(intrinsics.cy + 0.5) * sy - 0.5,
                                   width=w, height=h)
        elif self._pinhole is not None:
            intr = None  # a pose-only frame keeps the pinhole of the images
        if intr is not None:
            s = self.config.image_stride
            K = intr.K.copy()
            if s > 1:  # pixel u' of the strided image is pixel s * u' of the full one
                K[:2] /= s
            height, width = self._stride(np.zeros((intr.height, intr.width), np.uint8)).shape
            key = (tuple(np.round(K.ravel(), 6)), width, height)
            if key != self._pinhole:
                self._pinhole = key
                self.rec.log(paths.CAMERA, rr.Pinhole(image_from_camera=K, resolution=[width, height],
                                                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
        # the camera's images are most of a recording: RGB as JPEG, depth in millimetres (uint16),
        # labels as uint8 when the ids fit, so the file is about a third of raw pixels and opens faster
        if rgb is not None:
            self.rec.log(paths.CAMERA_RGB, rr.Image(self._stride(np.asarray(rgb, np.uint8))).compress(JPEG_QUALITY))
        if depth is not None:
            self.rec.log(paths.CAMERA_DEPTH, rr.DepthImage(depth_mm(self._stride(depth)), meter=1000.0))
        if semantic is not None:
            sem = self._stride(np.asarray(semantic))
            self.rec.log(paths.CAMERA_SEMANTIC,
                         rr.SegmentationImage(sem.astype(np.uint8 if sem.size == 0 or sem.max() < 256 else np.uint16)))
        if not self._layout_sent:
            self._layout_at(frame_index, intrinsics, depth)

    def log_trajectory(self, positions_by_map: Mapping[int, np.ndarray], frame_index: Optional[int] = None) -> None:
        """The camera path of each map: ``{map id: (N, 3) positions}`` (one line strip per map)."""
        if not self.enabled:
            return
        static = self._time_or_static(frame_index)
        strips, colours, labels = [], [], []
        for map_id in sorted(positions_by_map):
            p = np.asarray(positions_by_map[map_id], dtype=np.float32).reshape(-1, 3)
            if len(p) >= 2:
                strips.append(p)
                colours.append(_map_colour(map_id))
                labels.append(f"map {map_id}")
        self.rec.log(paths.TRAJECTORY, rr.LineStrips3D(strips, colors=colours or None, labels=labels or None,
                                                       radii=0.01), static=static)

    def log_keyframes(self, poses: Mapping[int, np.ndarray], map_ids: Optional[Mapping[int, int]] = None,
                      frame_index: Optional[int] = None) -> None:
        """Keyframe positions ``{keyframe id: (4, 4) T_world_cam}``, coloured by ``map_ids`` when given."""
        if not self.enabled:
            return
        static = self._time_or_static(frame_index)
        ids = sorted(poses)
        pos = np.array([np.asarray(poses[i])[:3, 3] for i in ids], dtype=np.float32).reshape(-1, 3)
        colours = [_map_colour(map_ids.get(i, 0)) for i in ids] if map_ids is not None else None
        self.rec.log(paths.KEYFRAMES, rr.Points3D(pos, colors=colours, labels=[str(i) for i in ids],
                                                  show_labels=False, radii=0.03), static=static)

    def log_subspaces(self, cubes: Mapping[WorkerKey, Cube], active_map: Optional[int] = None,
                      frame_index: Optional[int] = None, merged_into: Optional[Mapping[int, int]] = None) -> None:
        """The ``(map, subspace) -> Cube`` workers' networks as labelled outlines where they are: each
        box is the cube grown by its margin (what the network covers, its mesh included), in the map
        frame, rotated with the grid. The active map's boxes (those of maps merged into it included)
        are drawn thicker in its colour, the other maps' thin and grey (see ``subspace_boxes``)."""
        if not self.enabled:
            return
        static = self._time_or_static(frame_index)
        b = subspace_boxes(cubes, active_map, merged_into)
        self.rec.log(paths.SUBSPACES, rr.Boxes3D(centers=b["centers"], half_sizes=b["half_sizes"],
                                                 quaternions=[rr.Quaternion(xyzw=q) for q in b["quaternions"]] or None,
                                                 colors=b["colors"], labels=b["labels"], radii=b["radii"],
                                                 fill_mode="majorwireframe", show_labels=True), static=static)

    def log_mesh(self, map_id: int, key: SubspaceKey, vertices: np.ndarray, faces: np.ndarray, *,
                 vertex_colors: Optional[np.ndarray] = None, vertex_normals: Optional[np.ndarray] = None,
                 class_ids: Optional[np.ndarray] = None, semantic_colors: Optional[np.ndarray] = None,
                 translation: Optional[np.ndarray] = None, frame_index: Optional[int] = None) -> None:
        """One worker's mesh at ``world/mesh/<map>/<subspace>``: ``vertices: (V, 3)``, ``faces: (F, 3)``
        int, optional ``vertex_colors: (V, 3) uint8`` (the colour head's RGB), ``vertex_normals: (V, 3)``,
        ``class_ids: (V,)``. ``semantic_colors: (V, 3) uint8`` logs the same surface again, in its
        class colours, at ``world/mesh_semantic/<map>/<subspace>`` (the layout's semantic tab).
        ``translation: (3,)`` moves local-frame vertices to the map frame (the subspace centre)."""
        if not self.enabled:
            return
        static = self._time_or_static(frame_index)
        v = np.asarray(vertices, np.float32)
        f = np.asarray(faces, np.uint32)
        n = None if vertex_normals is None else np.asarray(vertex_normals, np.float32)
        variants = [(paths.mesh_path(map_id, key), vertex_colors)]
        if semantic_colors is not None:
            variants.append((paths.mesh_path(map_id, key, semantic=True), semantic_colors))
        for i, (path, colours) in enumerate(variants):
            if translation is not None:
                self.rec.log(path, rr.Transform3D(translation=np.asarray(translation, np.float64)), static=static)
            self.rec.log(path, rr.Mesh3D(
                vertex_positions=v, triangle_indices=f, vertex_normals=n,
                vertex_colors=None if colours is None else np.asarray(colours, np.uint8),
                class_ids=None if class_ids is None or i else np.asarray(class_ids, np.uint16),
            ), static=static)

    def _preview_tile(self, map_id: int, key: SubspaceKey, width: int, height: int) -> None:
        """A network's first preview: its tile's place in the preview views (a static 2D translation:
        networks one below the other in the order they first report, a small gap between them; the
        panels are about square, so a column of 4:3 tiles shows them larger than a row), an outline
        and a label just inside the tile's top edge. rerun draws a box's label under the box, at a
        fixed size on screen, and (0.41) where the box is before its entity's transform: the label
        is a flat box along the tile's top edge in the view's own coordinates
        (``paths.preview_label_path``), so it hangs inside its own tile at any zoom."""
        wk = (int(map_id), tuple(int(k) for k in key))
        if wk in self._tiles:
            return
        y = self._next_tile_y
        self._tiles[wk] = y
        self._next_tile_y = y + height + max(2, height // 20)
        colour = [_map_colour(map_id)]
        for ch in PREVIEW_CHANNELS:
            path = paths.preview_path(map_id, key, ch)
            self.rec.log(path, rr.Transform3D(translation=[0.0, float(y), 0.0]), static=True)
            self.rec.log(f"{path}/{PREVIEW_LABEL}", rr.Boxes2D(mins=[0, 0], sizes=[width, height], colors=colour),
                         static=True)
            self.rec.log(paths.preview_label_path(map_id, key, ch),
                         rr.Boxes2D(mins=[0, y], sizes=[width, 0], labels=[f"map {map_id} / {key_id(key)}"],
                                    colors=colour, show_labels=True), static=True)

    def log_preview(self, map_id: int, key: SubspaceKey, iteration: int, *, rgb: Optional[np.ndarray] = None,
                    depth: Optional[np.ndarray] = None, semantic: Optional[np.ndarray] = None,
                    frame_index: Optional[int] = None) -> None:
        """A worker's preview render on the ``iteration`` timeline (and on ``frame`` at ``frame_index``,
        the newest camera frame, when given): ``rgb: (H, W, 3) uint8``, ``depth: (H, W)`` metres,
        ``semantic: (H, W)`` class ids (or ``(H, W, 3) uint8`` colours). The network's tile sits
        beside the others' in the preview views (the layout does not change)."""
        if not self.enabled:
            return
        first = next((a for a in (rgb, depth, semantic) if a is not None), None)
        if first is None:
            return
        h, w = self._stride(np.asarray(first)).shape[:2]
        self._preview_tile(map_id, key, w, h)
        self._at_iteration(iteration, frame_index)
        if rgb is not None:
            self.rec.log(paths.preview_path(map_id, key, "rgb"), rr.Image(self._stride(rgb)))
        if depth is not None:
            self.rec.log(paths.preview_path(map_id, key, "depth"),
                         rr.DepthImage(self._stride(np.asarray(depth, np.float32)), meter=1.0))
        if semantic is not None:
            sem = self._stride(np.asarray(semantic))
            archetype = rr.Image(sem.astype(np.uint8)) if sem.ndim == 3 else rr.SegmentationImage(sem.astype(np.uint16))
            self.rec.log(paths.preview_path(map_id, key, "semantic"), archetype)

    def log_stats(self, map_id: int, key: SubspaceKey, iteration: int, values: Mapping[str, float],
                  frame_index: Optional[int] = None) -> None:
        """Scalars of a worker (losses, keyframe count) at ``mapper/stats/<name>/<map>/<subspace>`` on
        ``iteration`` (and ``frame`` at ``frame_index``). ``loss`` is plotted as ``log10_loss`` (one
        spike early in training no longer flattens the rest of the curve)."""
        if not self.enabled:
            return
        wk = (int(map_id), tuple(int(k) for k in key))
        if wk not in self._series:  # each network's curves in a colour of their own, named by it
            self._series.add(wk)
            colour = _SERIES_COLOURS[(len(self._series) - 1) % len(_SERIES_COLOURS)]
            for name in sorted(values):
                shown = "log10_loss" if name == "loss" else name
                self.rec.log(paths.stats_path(map_id, key, shown),
                             rr.SeriesLines(colors=[colour], names=[f"{map_id}/{key_id(key)}"]), static=True)
        self._at_iteration(iteration, frame_index)
        for name, value in sorted(values.items()):
            value = float(value)
            if name == "loss":
                name, value = "log10_loss", float(np.log10(value)) if value > 0 else float("nan")
            self.rec.log(paths.stats_path(map_id, key, name), rr.Scalars(value))

    def log_active_map(self, map_id: int, frame_index: int, detail: str = "") -> None:
        """The active map id as a scalar plot, and a line in the run log."""
        if not self.enabled:
            return
        self._at_frame(frame_index)
        self.rec.log(paths.ACTIVE_MAP, rr.Scalars(float(map_id)))
        self.rec.log(paths.LOG, rr.TextLog(f"active map {map_id}" + (f": {detail}" if detail else ""), level="INFO"))

    def log_text(self, text: str, level: str = "INFO", frame_index: Optional[int] = None) -> None:
        """A line in the run log (``level``: TRACE, DEBUG, INFO, WARN, ERROR)."""
        if not self.enabled:
            return
        # not static even without a frame: a static log would keep only its last line
        self._time_or_static(frame_index)
        self.rec.log(paths.LOG, rr.TextLog(text, level=level))

    def _time_or_static(self, frame_index: Optional[int]) -> bool:
        """Set the ``frame`` time, or with no frame index say the data is static (True)."""
        if frame_index is None:
            self.rec.reset_time()
            return True
        self._at_frame(frame_index)
        return False


def depth_mm(depth: np.ndarray) -> np.ndarray:
    """Depth in metres -> uint16 millimetres (0 stays invalid; beyond 65.5 m clipped)."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)


def view_coordinates_for_up(up: Sequence[float]):
    """Right-handed ``rr.ViewCoordinates`` whose up is the signed world axis nearest ``up: (3,)``."""
    u = np.asarray(up, dtype=np.float64).reshape(3)
    axis = int(np.argmax(np.abs(u)))
    sign = "UP" if u[axis] > 0 else "DOWN"
    return getattr(rr.ViewCoordinates, f"RIGHT_HAND_{'XYZ'[axis]}_{sign}")


def subspace_boxes(cubes: Mapping[WorkerKey, Cube], active_map: Optional[int] = None,
                   merged_into: Optional[Mapping[int, int]] = None) -> Dict[str, list]:
    """The boxes ``log_subspaces`` draws, as plain arrays (``centers``, ``half_sizes``,
    ``quaternions`` xyzw, ``colors``, ``labels``, ``radii``), one per worker in key order: the cube
    grown by its margin around ``Cube.local_to_map(0)``, rotated by ``T_map_grid``. ``merged_into``:
    absorbed map -> the map it is part of now (its boxes take that map's colour; a merge moved them
    into its frame)."""
    out: Dict[str, list] = {k: [] for k in ("centers", "half_sizes", "quaternions", "colors", "labels", "radii")}
    merged_into = dict(merged_into or {})
    for wk in sorted(cubes):
        c = cubes[wk]
        m = wk[0]
        final = merged_root(m, merged_into)
        active = active_map is None or final == active_map
        out["centers"].append(c.local_to_map(np.zeros((1, 3)))[0].astype(np.float32))
        out["half_sizes"].append([0.5 * c.size + c.margin] * 3)
        out["quaternions"].append(np.asarray(rot_to_quat(c.T_map_grid[:3, :3]), np.float32))
        out["colors"].append(_map_colour(final) if active else np.array([128, 128, 128], np.uint8))
        out["labels"].append(f"map {m} / {key_id(wk[1])}" + (f" (in map {final})" if final != m else "")
                             + (" (active)" if active and active_map is not None else ""))
        out["radii"].append(0.015 if active else 0.006)
    return out
