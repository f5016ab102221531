"""The embedded synthetic scene: geometry, labels, path and generation (on ``synthetic/small``)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from semslam.data import open_dataset
from semslam.data.synthetic import (
    DepthNoise,
    SyntheticScene,
    SyntheticSequence,
    cache_root,
    generate,
    known_scenes,
    load_class_mesh,
    scene_sdf,
)
from semslam.data.synthetic_camera import loop_return_index, orbit_path, path_length
from semslam.data.synthetic_primitives import primitive_mesh, primitive_sdf
from semslam.errors import DatasetError
from semslam.geometry import invert_T, transform_points
from semslam.geometry.camera import backproject_depth, project_points


@pytest.fixture(scope="module")
def small() -> SyntheticSequence:
    # generated into the per-session test cache that conftest sets (never the user's)
    return open_dataset("synthetic/small")


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene("small")


def test_small_opens_in_replica_layout(small):
    assert isinstance(small, SyntheticSequence) and small.name == "synthetic/small"
    assert len(small) == 60 and small.has_poses and small.has_semantics
    i = small.intrinsics
    assert (i.width, i.height, i.fx, i.cx, i.cy) == (320, 240, 262.5, 159.5, 119.5)
    folder = small.folder
    assert folder.parent == cache_root() / "synthetic" and folder.name.startswith("small-")
    for rel in ("results/frame000059.jpg", "results/depth000059.png", "traj.txt", "cam_params.json", "mesh.ply",
                "scene.json", "semantic_class/semantic_class_59.png", "semantic_instance/semantic_instance_59.png"):
        assert (folder / rel).is_file(), rel
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".tmp")]
    f = small[7]
    assert f.rgb.shape == (240, 320, 3) and f.depth.dtype == np.float32 and np.all(f.depth > 0.5)
    assert f.timestamp == pytest.approx(7 / 30.0)
    # a second open reuses the cache folder
    assert open_dataset("synthetic/small").folder == folder


def test_classes_and_instances_present(small):
    desc = json.loads(small.scene_json.read_text())
    names = desc["class_names"]
    assert names[0] == "unknown" and len(names) >= 9 and tuple(names) == small.class_names
    inst_class = {int(k): v["class_id"] for k, v in desc["instances"].items()}
    objects = {k for k, c in inst_class.items() if names[c] not in ("floor", "wall", "ceiling")}
    assert len(objects) >= 8 and len({inst_class[k] for k in objects}) >= 8
    seen_cls, seen_inst = set(), set()
    for k in range(0, len(small), 8):
        f = small[k]
        seen_cls |= set(np.unique(f.semantic).tolist())
        seen_inst |= set(np.unique(f.instance).tolist())
        # every pixel's instance belongs to its class
        lut = np.zeros(max(inst_class) + 1, dtype=np.int32)
        for iid, c in inst_class.items():
            lut[iid] = c
        np.testing.assert_array_equal(lut[f.instance], f.semantic)
    assert len(seen_cls - {0}) >= 8 and len(seen_inst) >= 12
    kinds = {p["kind"] for p in desc["primitives"]}
    assert kinds == {"box", "cylinder", "sphere"}
    lo, hi = np.array(desc["bounds"])
    assert np.all(hi - lo >= [6.0, 5.0, 3.0])


def _interp_inv_depth(depth: np.ndarray, uv: np.ndarray):
    """Bilinear 1/z at ``uv`` (exact on planes) where the 2x2 neighbourhood is valid and within
    2 cm; returns z and the mask."""
    H, W = depth.shape
    u0 = np.floor(uv[:, 0]).astype(int)
    v0 = np.floor(uv[:, 1]).astype(int)
    ok = (u0 >= 0) & (v0 >= 0) & (u0 < W - 1) & (v0 < H - 1)
    u0, v0, uv = u0[ok], v0[ok], uv[ok]
    n = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], axis=1)
    good = np.all(n > 0, axis=1) & (n.max(axis=1) - n.min(axis=1) < 0.02)
    a = uv[:, 0] - u0
    b = uv[:, 1] - v0
    inv = 1.0 / np.where(n > 0, n, 1.0)
    zi = 1.0 / ((1 - a) * (1 - b) * inv[:, 0] + a * (1 - b) * inv[:, 1] + (1 - a) * b * inv[:, 2] + a * b * inv[:, 3])
    mask = np.zeros(len(ok), dtype=bool)
    idx = np.flatnonzero(ok)[good]
    mask[idx] = True
    z = np.zeros(len(ok))
    z[idx] = zi[good]
    return z, mask


@pytest.mark.parametrize("i,j", [(0, 1), (10, 14), (40, 41)])
def test_multi_view_depth_consistency(small, i, j):
    """Back-project frame i with its pose, project into frame j: the depths agree to 1 mm where
    the point is visible in j."""
    fi, fj = small[i], small[j]
    intr = small.intrinsics
    pts_cam = backproject_depth(fi.depth, intr)[::2, ::2].reshape(-1, 3)
    pts_cam = pts_cam[pts_cam[:, 2] > 0]
    T_j_i = invert_T(fj.T_world_cam) @ fi.T_world_cam
    pj = transform_points(T_j_i, pts_cam)
    uv, z = project_points(pj, intr)
    front = z > 0.1
    zj, ok = _interp_inv_depth(fj.depth, uv[front])
    err = z[front][ok] - zj[ok]
    visible = np.abs(err) < 0.01  # farther than 1 cm behind j's surface: occluded in j
    assert visible.sum() > 0.4 * len(pts_cam)
    e = np.abs(err[visible])
    assert np.median(e) < 2e-4 and np.quantile(e, 0.99) < 1e-3


def test_depth_is_the_ray_cast_distance_to_the_sdf_zero_set(small):
    """Sphere-trace scene_sdf along pixel rays: it stops where the stored depth says."""
    rng = np.random.default_rng(1)
    intr = small.intrinsics
    for k in (3, 45):
        f = small[k]
        u = rng.integers(0, intr.width, 60)
        v = rng.integers(0, intr.height, 60)
        d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(60)], axis=1)
        d = d_cam @ f.T_world_cam[:3, :3].T
        d_unit = d / np.linalg.norm(d, axis=1, keepdims=True)
        o = f.T_world_cam[:3, 3]
        s = np.zeros(60)
        for _ in range(400):
            step = small.sdf(o + s[:, None] * d_unit)
            s += step
            if np.all(np.abs(step) < 1e-6):
                break
        z = s / np.linalg.norm(d, axis=1)  # along-ray distance -> z-depth
        np.testing.assert_allclose(f.depth[v, u], z, atol=1e-3)


def test_exact_sdf_agrees_with_the_mesh(small, scene):
    mesh, cls, inst = load_class_mesh(small.mesh_path)
    assert len(cls) == len(mesh.vertices) and set(np.unique(cls)) >= set(range(1, 13))
    pts, _ = trimesh.sample.sample_surface(mesh, 4000, seed=0)
    assert np.abs(small.sdf(pts)).max() < 1e-3
    # in free space the SDF is the distance to the mesh
    rng = np.random.default_rng(2)
    cand = rng.uniform([-3.1, -2.5, 0.05], [3.1, 2.5, 2.95], size=(400, 3))
    cand = cand[small.sdf(cand) > 0][:25]
    tris = mesh.triangles
    for p in cand:
        cp = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), axis=0))
        dist = np.linalg.norm(cp - p, axis=1).min()
        assert abs(dist - small.sdf(p[None])[0]) < 1e-3
    # sign: camera centres and the room centre are free; solids and outside the room are not
    assert np.all(small.sdf(small.reference_poses()[:, :3, 3]) >= 0.5)
    inside = np.array([p.center for p in scene.primitives if not p.inverted])
    assert np.all(small.sdf(inside) < 0)
    outside = np.array([[0.0, 0.0, -0.3], [0.0, 0.0, 3.4], [4.0, 0.0, 1.0], [0.0, -3.0, 1.0]])
    np.testing.assert_allclose(small.sdf(outside), [-0.3, -0.4, -0.8, -0.4])
    assert scene_sdf(np.array([[0.0, 0.0, 1.5]]), "room0")[0] == pytest.approx(1.5)


def test_primitives_touch_but_never_overlap(scene):
    """Surface points of each primitive are never inside another one (so the mesh is exact)."""
    for k, p in enumerate(scene.primitives):
        m, _ = primitive_mesh(p)
        pts = trimesh.sample.sample_surface(m, 300, seed=k)[0]
        for q in scene.primitives:
            if q is not p:
                assert primitive_sdf(q, pts).min() > -1e-6, (p.name, q.name)


def test_loop_closes_and_path_covers_the_room(small):
    poses = small.reference_poses()
    first, last = poses[0], poses[-1]
    assert np.linalg.norm(last[:3, 3] - first[:3, 3]) < 0.3
    R = first[:3, :3].T @ last[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle < 5.0
    assert path_length(poses) >= 4.0
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.5 * steps.min()  # smooth: no jumps
    # the view direction sweeps all the way round (every wall is looked at)
    yaw = np.unwrap(np.arctan2(poses[:, 1, 2], poses[:, 0, 2]))
    assert yaw[-1] - yaw[0] > np.radians(350)
    for k in (0, 40):
        f = small[k]
        assert np.any(f.semantic == 2)  # a wall in view


def test_room0_and_apartment_descriptions():
    room = SyntheticScene("room0")
    assert room.intrinsics.width == 640 and room.intrinsics.fx == 525.0
    poses = room.poses()
    assert len(poses) >= 300 and path_length(poses) >= 4.0
    # the orbit returns to its start, then flies its first part again (for the loop closer)
    r = loop_return_index(len(poses), room.variant.overlap)
    assert room.variant.overlap >= 0.2 and 200 <= r < len(poses) - 50
    assert np.allclose(poses[r], poses[0], atol=1e-9)
    assert np.allclose(poses[r + 40], poses[40], atol=1e-9)
    assert np.linalg.norm(poses[r // 2, :3, 3] - poses[0, :3, 3]) > 1.0  # it went round in between
    apt = SyntheticScene("apartment")
    lo = np.min([p.aabb()[0] for p in apt.primitives], axis=0)
    hi = np.max([p.aabb()[1] for p in apt.primitives], axis=0)
    assert hi[0] - lo[0] >= 12.0
    ap = apt.poses()
    c = ap[:, :3, 3]
    assert c[:, 0].max() - c[:, 0].min() > 10.0 and np.linalg.norm(c[-1] - c[0]) < 0.3
    assert apt.sdf(c).min() >= 0.5
    # the walk visits all three rooms, which span three 5 m cubes along x
    assert {int(np.floor((x + 7.5) / 5.0)) for x in c[:, 0]} == {0, 1, 2}
    # doorways are open, the partition walls elsewhere are solid
    assert apt.sdf(np.array([[2.5, 1.0, 1.0], [-2.5, -1.0, 1.0]])).min() > 0.4
    assert apt.sdf(np.array([[2.5, 0.0, 1.0], [2.5, 1.0, 2.5]])).max() < 0


def test_render_is_deterministic_and_seeded(scene):
    pose = scene.poses()[5]
    a = scene.render(pose)
    b = SyntheticScene("small").render(pose)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    c = SyntheticScene("small", seed=1).render(pose)
    np.testing.assert_array_equal(a["depth"], c["depth"])  # the seed picks textures, not geometry
    assert np.abs(a["rgb"].astype(int) - c["rgb"].astype(int)).mean() > 5


def _digest(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_generation_is_byte_identical_and_worker_independent(small, tmp_path):
    out = generate("small", tmp_path / "again", seed=0, workers=1, progress=False)
    assert _digest(out) == _digest(small.folder)
    with pytest.raises(DatasetError, match="already exists"):
        generate("small", out, progress=False)


def test_unknown_scene_lists_known_ones():
    with pytest.raises(DatasetError, match="unknown synthetic scene 'nope'.*room0.*small.*apartment"):
        open_dataset("synthetic/nope")
    assert {"room0", "small", "apartment"} <= set(known_scenes())


def test_open_generated_folder_with_format(small):
    seq = open_dataset(small.folder, format="synthetic", max_frames=3)
    assert len(seq) == 3 and seq.name == "synthetic/small" and seq.mesh_path.is_file()


def test_depth_noise_model():
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[0] = 0.0
    noise = DepthNoise(sigma=0.005, holes=0.2)
    a = noise.apply(depth, (0, 1))
    np.testing.assert_array_equal(a, noise.apply(depth, (0, 1)))
    assert np.all(a[0] == 0)
    valid = a[1:] > 0
    assert 0.05 < 1 - valid.mean() < 0.4
    assert 0.01 < np.std(a[1:][valid] - 2.0) < 0.04  # sigma * z^2 = 2 cm
    np.testing.assert_array_equal(DepthNoise().apply(depth, (0, 1)), depth)
    with pytest.raises(DatasetError):
        DepthNoise(sigma=-1.0)


def test_orbit_overlap_revisits_the_start():
    plain = orbit_path(61)
    again = orbit_path(79, overlap=0.3)
    r = loop_return_index(79, 0.3)
    assert r == 60
    # the same orbit sampled at the same angles, then its first 30 % once more
    assert np.allclose(again[: r + 1], plain, atol=1e-9)
    assert np.allclose(again[r:], plain[: 79 - r], atol=1e-9)
    with pytest.raises(ValueError, match="overlap"):
        orbit_path(10, overlap=-0.1)


def test_cache_key_follows_the_code_not_its_layout(monkeypatch, tmp_path):
    """A lint pass (layout, comments) keeps the generated scenes; a change in what the code says
    makes new ones."""
    import semslam.data.synthetic as syn

    here = Path(syn.__file__).resolve().parent
    for name in syn._MODULES:
        (tmp_path / name).write_text((here / name).read_text())

    def digest_of(folder):
        monkeypatch.setattr(syn, "__file__", str(folder / "synthetic.py"))
        try:
            return syn.cache_key("small")
        finally:
            monkeypatch.setattr(syn, "__file__", str(here / "synthetic.py"))

    base = digest_of(tmp_path)
    assert base == syn.cache_key("small")
    target = tmp_path / syn._MODULES[-1]
    target.write_text("# a comment\n" + target.read_text().replace("\n\n\n", "\n\n\n\n", 1))
    assert digest_of(tmp_path) == base
    target.write_text(target.read_text() + "\nEXTRA = 1\n")
    assert digest_of(tmp_path) != base


def test_room0_loss_covers_a_stretch_of_the_orbit(tmp_path):
    """``room0_loss``: room0's orbit over 400 frames with frames 80-179 covered (blank image, no
    depth, unknown labels) while the camera goes on, written and read back like any frame."""
    from semslam.data.io import read_depth, read_labels, read_rgb
    from semslam.data.synthetic import COVERED_RGB, DEPTH_SCALE, _render_frames, cache_key

    assert "room0_loss" in known_scenes()
    sc = SyntheticScene("room0_loss")
    v = sc.variant
    assert (v.covered_start, v.covered_frames, v.frames) == (80, 100, 400)
    # longer than ORB-SLAM3's 3 s of relocalisation attempts at 30 Hz
    assert v.covered_frames / 30.0 > 3.0
    covered = [i for i in range(v.frames) if v.is_covered(i)]
    assert covered == list(range(80, 180))
    poses = sc.poses()
    # the reference keeps every frame: the camera moves on along room0's orbit while covered
    np.testing.assert_allclose(poses, orbit_path(400, overlap=0.3), atol=1e-12)
    assert np.linalg.norm(poses[179, :3, 3] - poses[80, :3, 3]) > 0.5
    # after the cover the orbit comes back over the start (the first map's ground)
    r = loop_return_index(400, 0.3)
    assert 180 + 60 < r < 400 - 60
    assert cache_key("room0_loss") != cache_key("room0") and cache_key("room0_loss") == cache_key("room0_loss")
    for sub in ("results", "semantic_class", "semantic_instance"):
        (tmp_path / sub).mkdir()
    assert _render_frames(sc, poses, DepthNoise(), str(tmp_path), [79, 80, 179]) == 3

    def frame(i):
        return (read_rgb(tmp_path / "results" / f"frame{i:06d}.jpg"),
                read_depth(tmp_path / "results" / f"depth{i:06d}.png", DEPTH_SCALE),
                read_labels(tmp_path / "semantic_class" / f"semantic_class_{i}.png"),
                read_labels(tmp_path / "semantic_instance" / f"semantic_instance_{i}.png"))

    rgb, depth, sem, inst = frame(79)
    assert rgb.std() > 10 and np.mean(depth > 0) > 0.9 and np.any(sem > 0)  # the last frame seen
    for i in (80, 179):
        rgb, depth, sem, inst = frame(i)
        assert rgb.shape == (480, 640, 3) and np.all(np.abs(rgb.astype(int) - COVERED_RGB) <= 1)
        assert depth.shape == (480, 640) and not np.any(depth) and not np.any(sem) and not np.any(inst)
    # deterministic: the covered frame is the same bytes again
    before = (tmp_path / "results" / "frame000080.jpg").read_bytes()
    _render_frames(sc, poses, DepthNoise(), str(tmp_path), [80])
    assert (tmp_path / "results" / "frame000080.jpg").read_bytes() == before
