"""The app's final phase: sub-meshes merged through each subspace's Cube (a rotated grid frame),
the mapper workers' figures, and the held-out figures of one map scored through the app and
through tools/map_offline.py (the same library evaluation, the same numbers)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from semslam.data.frame import RGBDFrame
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, make_T, transform_points
from semslam.keyframes.atlas import merged_root
from semslam.keyframes.cube import Cube
from semslam_app import runfolder
from semslam_app.finalize import heldout_block, map_cubes, merge_run_meshes, workers_block

REPO = Path(__file__).resolve().parents[2]


def _write_worker(folder: Path, cube: Cube) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "worker.json").write_text(json.dumps({**cube.to_dict(), "keyframes": [], "iterations": 0}))


def test_merged_submeshes_of_a_rotated_grid_land_in_the_map_frame_without_overlap(tmp_path):
    T_map_grid = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([1.0, 2.0, 0.5]))
    size, margin = 4.0, 0.3
    cubes = [Cube(key=(i, 0, 0), center=np.array([(i + 0.5) * size, 2.0, 2.0]), size=size, margin=margin,
                  T_map_grid=T_map_grid) for i in range(2)]
    # a bar across both cubes (grid frame), with vertex colours
    bar = trimesh.creation.box(extents=(7.0, 1.0, 1.0)).subdivide().subdivide().subdivide()
    bar.apply_translation((4.0, 2.0, 2.0))
    bar.visual.vertex_colors = np.tile(np.array([[200, 30, 40, 255]], np.uint8), (len(bar.vertices), 1))
    run = tmp_path / "run"
    for cube in cubes:
        # each worker meshes what its grown cube covers, in its local frame: the parts overlap
        keep = cube.contains(bar.triangles_center, grown=True)
        part = bar.copy()
        part.update_faces(keep)
        part.remove_unreferenced_vertices()
        part.apply_translation(-cube.center)
        folder = runfolder.subspace_dir(run, 0, cube.id)
        _write_worker(folder, cube)
        part.export(folder / runfolder.MESH)
    lines = []
    found = map_cubes(run, lines.append)
    assert [c.id for c, _ in found[0]] == ["0_0_0", "1_0_0"]
    out = merge_run_meshes(run, found, lines.append)
    merged = trimesh.load(run / runfolder.MESH, process=False, force="mesh")
    assert out["main_map"] == 0 and out["faces"] == len(merged.faces) == len(bar.faces)
    assert merged.area == pytest.approx(bar.area, rel=1e-9)  # every face once: no overlap, no gap
    bar_map = transform_points(T_map_grid, np.asarray(bar.vertices))
    d, _ = cKDTree(bar_map).query(np.asarray(merged.vertices))
    assert d.max() < 1e-6  # where the bar is in the map frame
    assert np.all(np.asarray(merged.visual.vertex_colors)[:, :3] == (200, 30, 40))
    assert any(line.startswith("meshes: map 0: 2 of 2 sub-meshes merged") for line in lines)


def test_a_folder_without_cube_keys_is_left_out(tmp_path):
    run = tmp_path / "run"
    folder = runfolder.subspace_dir(run, 0, "0_0_0")
    folder.mkdir(parents=True)
    (folder / "worker.json").write_text(json.dumps({"keyframes": [], "iterations": 3}))
    lines = []
    assert map_cubes(run, lines.append) == {} and "left out" in lines[0]


def test_workers_block_takes_the_mapper_summaries():
    summaries = {"tracker": {"frames": 10}, "mapper-0-0_0_0": {"keyframes": 7, "iterations": 140, "train_s": 12.5,
                                                              "other": 1},
                 "mapper-0-1_0_0": {"iterations": 20, "lr": 5e-4},
                 "mapper-0-2_0_0": {"iterations": 0, "lr": float("nan")}}
    assert workers_block(summaries) == {"mapper-0-0_0_0": {"keyframes": 7, "iterations": 140, "train_s": 12.5},
                                        "mapper-0-1_0_0": {"iterations": 20, "lr": 5e-4},
                                        "mapper-0-2_0_0": {"iterations": 0}}  # never trained: no rate


# --------------------------------------------------------------------------------------------------
# one tiny map, scored through the app's final phase and through map_offline
# --------------------------------------------------------------------------------------------------

INTR = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
CLASSES = ["unknown", "x wall", "y wall", "z wall"]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    return make_T(np.stack([x, np.cross(z, x), z], 1), eye)


def _box_room(T: np.ndarray):
    """Colour, depth and labels of the inside of the box [-1, 1]^3 seen from ``T`` (dataset frame):
    each wall's class is its axis; a patch of the floor has id 9, beyond the 4-class palette."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width].astype(np.float64)
    d = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dw = d @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore"):
        t_axis = np.where(dw > 0, (1.0 - o) / dw, (-1.0 - o) / dw)
    axis = np.argmin(t_axis, axis=1)
    t = t_axis[np.arange(len(d)), axis]
    p = o + t[:, None] * dw
    rgb = (127.5 + 100.0 * np.cos(2.5 * p + axis[:, None])).clip(0, 255).astype(np.uint8)
    labels = (axis + 1).astype(np.int32)
    labels[(axis == 1) & (p[:, 1] > 0) & (p[:, 0] > 0.3)] = 9
    h, w = INTR.height, INTR.width
    return rgb.reshape(h, w, 3), t.reshape(h, w).astype(np.float32), labels.reshape(h, w)


class _Room:
    """A dataset of 12 frames inside the box room (reference poses in the dataset frame)."""

    class_names = CLASSES
    intrinsics = INTR

    def __init__(self):
        angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        self.poses = [_look_at(np.array([0.3 * np.cos(a), 0.1 * np.sin(2 * a), 0.3 * np.sin(a)]),
                               np.array([np.cos(a + 2.0), -0.2, np.sin(a + 2.0)])) for a in angles]

    def __len__(self):
        return len(self.poses)

    def __getitem__(self, i):
        rgb, depth, labels = _box_room(self.poses[i])
        return RGBDFrame(index=i, timestamp=i / 30.0, rgb=rgb, depth=depth, semantic=labels, T_world_cam=self.poses[i])



def test_one_map_gives_the_same_heldout_figures_through_the_app_and_map_offline(tmp_path, map_offline):
    from semslam.config.loader import load_config
    from semslam.eval.heldout import heldout_indices
    from semslam.mapping.checkpoint import load_checkpoint, save_checkpoint
    from semslam.mapping.config import MappingConfig
    from semslam.mapping.mapper import Mapper
    from semslam.semantics.labels import DatasetLabels
    from semslam_app.labels import run_palette, semantic_rgb

    seq = _Room()
    palette = run_palette(seq)
    # the network lives in its map's grid frame: here the dataset's frame, while the tracker's map
    # frame (trajectory.txt) is rotated and shifted from it
    T_map_grid = make_T(Rotation.from_euler("xyz", [10, -25, 40], degrees=True).as_matrix(), np.array([0.4, -1.0, 2.0]))
    cube = Cube(key=(0, 0, 0), center=np.zeros(3), size=2.0, margin=0.1, T_map_grid=T_map_grid)
    cfg = MappingConfig(profile="cpu", rays_per_step=256, hash_levels=8, hash_log2_table_size=12,
                        hash_finest_resolution=96, n_uniform=8, n_band=12, lr_warmup_iters=10, recent_fraction=0.0,
                        render_coarse_samples=48, render_fine_samples=16)
    lo, hi = cube.bounds(grown=True)
    mapper = Mapper(cfg, INTR, lo, hi, centre=cube.center, seed=0)
    keyframes = list(range(0, len(seq), 2))
    for i in keyframes:
        f = seq[i]
        mapper.add_keyframe(i, f.rgb, f.depth, f.T_world_cam, semantic_rgb(palette, f.semantic))
    mapper.step(150)

    run = tmp_path / "run"
    folder = runfolder.subspace_dir(run, 0, cube.id)
    _write_worker(folder, cube)
    save_checkpoint(mapper, folder / runfolder.CHECKPOINT)
    runfolder.write_tum(run / runfolder.TRAJECTORY, [(i / 30.0, T_map_grid @ seq.poses[i]) for i in range(len(seq))])
    (run / runfolder.FRAMES).write_text(
        "".join(f"{i} {i / 30.0:.6f} 0 ok {int(i in keyframes)}\n" for i in range(len(seq)))
    )

    app_cfg = load_config(overrides=["device=cpu", "runtime.heldout_scale=1.0", "runtime.heldout_every=1",
                                     "runtime.heldout_max_frames=3"])
    lines = []
    app = heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append))
    held = heldout_indices(len(seq), keyframes, range(len(seq)), 1, 3)
    tool = map_offline.heldout_metrics(
        load_checkpoint(folder / runfolder.CHECKPOINT).mapper, seq, held, palette, DatasetLabels(), has_sem=True,
        has_gt_labels=True, max_distance=app_cfg.semantics.max_distance)

    assert app["frames"] == tool["frames"] == 3 and app["resolution"] == tool["resolution"] == [64, 48]
    assert app["frame_indices"] == held
    for key in ("depth_l1_cm", "psnr_db", "ssim"):
        assert app[key] == pytest.approx(tool[key], rel=1e-4), key
    assert 0.0 < app["depth_l1_cm"] < 100.0 and app["psnr_db"] > 8.0
    # the id-9 floor patch is beyond the palette: counted as unknown, the semantic block is still there
    assert app["semantic"] is not None and app["semantic"]["miou"] == pytest.approx(tool["semantic"]["miou"], abs=1e-6)
    assert tool["semantic_input_labels"]["miou"] == pytest.approx(100.0)
    progress = [line.split(",")[0] for line in lines if "/3 frames" in line]
    assert progress == ["held-out 1/3 frames", "held-out 2/3 frames", "held-out 3/3 frames"]
    # views named by the caller (`semslam-eval --map --frames`: runs scored on the same views); the
    # figures of a frame do not depend on the company it is scored in
    mine = heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append), frames=[held[1], held[0]])
    assert mine["frame_indices"] == sorted(held[:2]) and mine["frames"] == 2
    one = heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append), frames=[held[0]])
    two = heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append), frames=[held[1]])
    assert mine["psnr_db"] == pytest.approx((one["psnr_db"] + two["psnr_db"]) / 2, rel=1e-6)
    with pytest.raises(DatasetError, match=f"held-out frame {keyframes[1]} of run .* is a keyframe"):
        heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append), frames=[held[0], keyframes[1]])
    with pytest.raises(DatasetError, match=f"held-out frame {len(seq)} of run .* is not in the sequence"):
        heldout_block(app_cfg, run, seq, lines.append, map_cubes(run, lines.append), frames=[len(seq)])


def test_a_merged_maps_meshes_join_the_survivors_in_mesh_ply(tmp_path):
    """Map 1 was merged into map 0 (merges.json): its network, re-anchored into map 0's frame (its
    cube's grid frame moved), meshes the part of the room map 0 did not see; mesh.ply holds both
    parts in map 0's frame, each cut by its own map's grid only (the two grids overlap)."""
    size, margin = 4.0, 0.3
    T1 = make_T(Rotation.from_euler("z", 70, degrees=True).as_matrix(), np.array([0.4, -1.0, 0.2]))
    # map 0's cube at the origin; map 1's grid sits at T1 in map 0's frame after its re-anchoring
    cube0 = Cube(key=(0, 0, 0), center=np.zeros(3), size=size, margin=margin)
    cube1 = Cube(key=(0, 0, 0), center=np.zeros(3), size=size, margin=margin).reanchored(T1)
    run = tmp_path / "run"
    wall0 = trimesh.creation.box(extents=(3.0, 0.1, 1.0))  # seen by map 0 (its frame)
    wall0.apply_translation((0.0, 1.5, 0.0))
    wall1 = trimesh.creation.box(extents=(0.1, 3.0, 1.0))  # seen by map 1 only, in map 0's frame
    wall1.apply_translation((1.5, 0.0, 0.0))
    for m, cube, wall in ((0, cube0, wall0), (1, cube1, wall1)):
        folder = runfolder.subspace_dir(run, m, cube.id)
        _write_worker(folder, cube)
        local = wall.copy()
        local.vertices = cube.map_to_grid(np.asarray(wall.vertices)) - cube.center
        local.export(folder / runfolder.MESH)
    lines = []
    runfolder.write_merges(run, {1: 0})
    assert runfolder.read_merges(run) == {1: 0}
    out = merge_run_meshes(run, map_cubes(run, lines.append), lines.append, merged_into=runfolder.read_merges(run))
    merged = trimesh.load(run / runfolder.MESH, process=False, force="mesh")
    assert out["main_map"] == 0 and out["maps"] == [0, 1] and len(merged.faces) == 24
    both = np.concatenate([np.asarray(wall0.vertices), np.asarray(wall1.vertices)])
    d, _ = cKDTree(both).query(np.asarray(merged.vertices))
    assert d.max() < 1e-6 and merged.area == pytest.approx(wall0.area + wall1.area, rel=1e-6)  # float32 PLY
    assert any("maps 0, 1 were merged into map 0" in line for line in lines)
    # each map's own mesh is still written; without the merge record the larger map alone is main
    assert (runfolder.map_dir(run, 1) / runfolder.MESH).is_file()
    alone = merge_run_meshes(run, map_cubes(run, lines.append), lines.append, export=False)
    assert alone["maps"] == [alone["main_map"]] and alone["faces"] == 12


def test_final_map_follows_merges():
    assert merged_root(0, {}) == 0
    assert merged_root(2, {1: 0, 2: 1}) == 0  # map 2 went into 1, which went into 0
    assert merged_root(1, {1: 1}) == 1  # a bad file cannot hang it


def test_map_ids_of_a_merged_run_are_the_surviving_map(tmp_path):
    """ATE of a merged run is that of one map: frames tracked in map 1 before the merge count as
    map 0's (trajectory.txt holds them in map 0's frame)."""
    from semslam.eval.trajectory import Trajectory
    from semslam_app.eval_cli import map_ids

    run = tmp_path / "run"
    run.mkdir()
    (run / runfolder.FRAMES).write_text("# index timestamp map_id state keyframe\n"
                                        + "".join(f"{i} {i / 30:.6f} {0 if i < 4 else 1} ok 0\n" for i in range(8)))
    traj = Trajectory(np.arange(8) / 30.0, np.tile(np.eye(4), (8, 1, 1)))
    assert map_ids(run, traj).tolist() == [0] * 4 + [1] * 4
    runfolder.write_merges(run, {1: 0})
    assert map_ids(run, traj).tolist() == [0] * 8
    # semslam-eval: one map's row; the online poses, still in map 1's frame for frames 4-7, get none
    from semslam_app.eval_cli import evaluate_run

    poses = np.stack([make_T(np.eye(3), [0.1 * i, 0.02 * i * i, 0.0]) for i in range(8)])
    runfolder.write_tum(run / runfolder.TRAJECTORY, zip(traj.timestamps, poses))
    runfolder.write_tum(run / runfolder.REFERENCE, zip(traj.timestamps, poses))
    online = poses.copy()
    online[4:, :3, 3] -= online[4, :3, 3]  # map 1's frame: its first camera at the origin
    runfolder.write_tum(run / runfolder.TRAJECTORY_ONLINE, zip(traj.timestamps, online))
    rows, per_map = evaluate_run(run)
    assert [r.name for r in rows] == ["frames"]  # no keyframes.txt here; no online row
    assert list(per_map) == [0] and per_map[0].stats.rmse < 1e-6
