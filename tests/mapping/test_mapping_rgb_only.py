"""Mapping without depth (``mapping.use_depth: false``): the switch, depth never read, the depth-free
terms, and a tiny scene whose surface comes out of colour and labels alone."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from semslam.config.typed import from_dict
from semslam.data.frame import RGBDFrame
from semslam.geometry import Intrinsics, look_at, transform_points
from semslam.mapping.config import RGB_ONLY, MappingConfig
from semslam.mapping.mapper import Mapper
from semslam.mapping.rgb_only import (
    blurred_gray,
    camera_clearance_loss,
    compute_losses_without_depth,
    depth_smoothness,
    eikonal_along_rays,
    multiview_ncc,
    patch_pixels,
    point_ray_losses,
)

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from ball_room import cast_ball_room  # noqa: E402

INTR = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)


def orbit(n, radius=0.7, height=0.1):
    """``n`` cameras on a circle around the origin, looking at it."""
    return [look_at(np.array([radius * np.cos(a), height, radius * np.sin(a)]), np.zeros(3))
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def textured_ball_room(T, half=1.0, r=0.35):
    """Analytic colour, depth and semantic colour of a textured ball of radius ``r`` at the origin inside
    a textured box room ``[-half, half]^3``, seen from ``T (4, 4)``. Colour without texture would
    say nothing about where a surface is (only silhouettes would)."""
    t, p, ball = cast_ball_room(T, INTR, half, np.zeros(3), r)
    walls = 128 + 100 * np.sin(3 * p)
    ball_tex = 128 + 100 * np.sin(10 * p[:, [1, 2, 0]] + 1.0)
    rgb = np.where(ball[:, None], ball_tex, walls).clip(0, 255).astype(np.uint8)
    sem = np.where(ball[:, None], [255, 0, 0], [0, 0, 255]).astype(np.uint8)
    h, w = INTR.height, INTR.width
    return rgb.reshape(h, w, 3), t.reshape(h, w).astype(np.float32), sem.reshape(h, w, 3)


def rgb_cfg(**kw) -> MappingConfig:
    base = dict(profile="cpu", use_depth=False, rays_per_step=256, hash_levels=8, hash_log2_table_size=12,
                hash_finest_resolution=96, n_coarse=16, n_importance=16, lr_warmup_iters=10, recent_fraction=0.0,
                render_coarse_samples=48, render_fine_samples=16)
    base.update(kw)
    return MappingConfig(**base)


def test_the_switch_and_its_overlay():
    cfg = from_dict(MappingConfig, {"use_depth": False}, prefix="mapping").resolved("cpu")
    assert not cfg.use_depth
    assert (cfg.w_depth, cfg.w_sdf, cfg.w_free_space) == (0.0, 0.0, 0.0)
    assert cfg.w_eikonal == RGB_ONLY["w_eikonal"] > 0 and cfg.sharpness == RGB_ONLY["sharpness"]
    # the network and schedule it was measured with: ReLU and no final decay (the depth mode's differ)
    assert cfg.mlp_negative_slope == 0.0 and cfg.lr_final >= cfg.lr
    assert MappingConfig().resolved("cpu").mlp_negative_slope > 0 and MappingConfig().lr_final < MappingConfig().lr
    # with depth nothing changes; a value set explicitly wins over the overlay
    assert MappingConfig().resolved("cpu").w_depth == 1.0
    assert MappingConfig(use_depth=False, w_eikonal=0.3).resolved("cpu").w_eikonal == 0.3
    assert MappingConfig(use_depth=False, profile="paper").resolved("cpu").n_coarse == 64
    # resolving twice changes nothing (a checkpoint's saved config resolves again on load)
    assert cfg.resolved("cpu") == cfg
    with pytest.raises(ValueError, match="w_depth needs depth"):
        MappingConfig(use_depth=False, w_depth=0.5).resolved("cpu")
    with pytest.raises(ValueError, match="edge_ray_fraction and mined_samples read depth"):
        MappingConfig(use_depth=False, mined_samples=4).resolved("cpu")
    assert MappingConfig(use_depth=False).resolved("cpu").mined_samples == 0  # the overlay's
    # the depth-edge rays are on by default and off without depth, unless a user sets them
    assert MappingConfig().edge_ray_fraction > 0
    assert MappingConfig(use_depth=False).resolved("cpu").edge_ray_fraction == 0.0
    with pytest.raises(ValueError, match="edge_ray_fraction and mined_samples read depth"):
        MappingConfig(use_depth=False, edge_ray_fraction=0.1).resolved("cpu")
    for bad in (dict(n_coarse=1), dict(n_importance=-1), dict(eikonal_points=0), dict(camera_clearance=-0.1)):
        with pytest.raises(ValueError):
            MappingConfig(**bad)


def test_depth_is_never_read():
    """Keyframe depth filled with NaN (or None): nothing the mapper computes is NaN, no keyframe keeps
    a depth map, a batch carries no depth, and the depth-free losses refuse one that does."""
    torch.set_num_threads(1)
    m = Mapper(rgb_cfg(), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
    for i, T in enumerate(orbit(3)):
        rgb, _, sem = textured_ball_room(T)
        m.add_keyframe(i, rgb, np.full(rgb.shape[:2], np.nan, np.float32) if i else None, T, sem)
    assert all(kf.depth is None for kf in m._keyframes.values())
    batch = m.sample_batch()
    assert "depth" not in batch and "exits" not in batch
    t = batch["t"]
    assert t.shape == (256, 32) and bool((t[:, 1:] >= t[:, :-1]).all())
    # the samples cover the rays inside the box (from the cameras at 0.7 m, at most ~3 m of ray)
    assert float(t.min()) >= m.cfg.near and float(t.max()) < 3.2
    st = m.step(5)
    assert np.isfinite(st.loss) and set(st.terms) == {"color", "semantic", "eikonal", "camera_clearance"}
    assert all(bool(torch.isfinite(p).all()) for p in m.field.parameters())
    out = m.render(orbit(3)[0], normals=False)
    assert all(np.isfinite(v).all() for v in out.values())
    with pytest.raises(ValueError, match="must not carry 'depth'"):
        compute_losses_without_depth(m.field, m.sharpness(), {**batch, "depth": torch.zeros(256)}, m.cfg)


def test_eikonal_and_camera_clearance_terms_on_analytic_fields():
    """The eikonal term is 0 on a distance field and 1 on twice one; the clearance term is 0 where the
    SDF around each camera is at least its clearance (minus the distance to it) and large where the
    camera is "inside" (negative SDF)."""
    m = Mapper(rgb_cfg(), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
    o = torch.zeros(64, 3)
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    t = torch.linspace(0.1, 2.0, 20).repeat(64, 1)
    m.field.sdf = lambda p: p[:, 2] - 1.0  # a plane: |grad| = 1
    assert float(eikonal_along_rays(m.field, o, d, t, 300, 0.01)) == pytest.approx(0.0, abs=1e-6)
    m.field.sdf = lambda p: 2.0 * (p[:, 2] - 1.0)
    assert float(eikonal_along_rays(m.field, o, d, t, 300, 0.01)) == pytest.approx(1.0, rel=1e-4)
    cams = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]).repeat_interleave(32, 0)
    m.field.sdf = lambda p: torch.full_like(p[:, 0], 0.5)  # 0.5 m from anything
    assert float(camera_clearance_loss(m.field, cams, 0.1, 64)) == 0.0
    m.field.sdf = lambda p: torch.full_like(p[:, 0], -0.1)  # inside
    assert float(camera_clearance_loss(m.field, cams, 0.1, 64)) >= 1.0
    # a surface 5 cm from the first camera: a shortfall only there, only within its 10 cm
    m.field.sdf = lambda p: (p - torch.tensor([0.05, 0.0, 0.0])).norm(dim=-1)
    assert 0.0 < float(camera_clearance_loss(m.field, cams, 0.1, 64)) < 0.5


def test_a_tiny_scene_gets_its_surface_from_colour_and_labels_alone():
    """Eight views of a textured ball in a textured room, no depth: 300 iterations move the surface seen
    at a held-out view's centre pixels from the initial box (the far wall) to the ball, and the SDF
    has the right sign in front of the ball and inside it."""
    torch.set_num_threads(1)
    m = Mapper(rgb_cfg(), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
    for i, T in enumerate(orbit(8)):
        rgb, _, sem = textured_ball_room(T)
        m.add_keyframe(i, rgb, None, T, sem)
    a = np.pi / 8  # between two keyframes
    T_view = look_at(np.array([0.6 * np.cos(a), 0.0, 0.6 * np.sin(a)]), np.zeros(3))
    _, depth, _ = textured_ball_room(T_view)
    centre = (slice(16, 32), slice(22, 42))  # the ball, about 0.25 m away

    def centre_error():
        d = m.render(T_view, semantics=False, normals=False)["depth"]
        e = np.where(d > 0, np.abs(d - depth), depth)  # no surface: the whole depth is the error
        return float(e[centre].mean())

    m.step(1)  # the inside-out initialisation and one iteration
    before = centre_error()
    m.step(300)
    after = centre_error()
    assert before > 0.8 and after < 0.1 and after < before / 8, (before, after)
    dirs = np.stack([np.cos(np.linspace(0, 2 * np.pi, 8, endpoint=False)), np.zeros(8),
                     np.sin(np.linspace(0, 2 * np.pi, 8, endpoint=False))], 1)
    free, inside = m.sdf(0.55 * dirs), m.sdf(0.1 * dirs)  # between the cameras and the ball; in the ball
    assert (free > 0).mean() >= 0.75 and (inside < 0).all(), (free, inside)



def test_point_ray_terms_on_analytic_fields():
    """On the rays through points of the plane z = 1 seen from z-up cameras through free space,
    with the plane's exact SDF: ``points`` (the SDF against ``z - t`` near the point) is 0,
    ``point_free`` is 0 and the rendered depth is the point's; points 3 cm behind the plane give
    ``points`` 0.5 (3 cm in units of the 6 cm truncation); a slab of "inside" between the cameras
    and the plane gives ``point_free`` > 0 and puts the rendered depth on the slab."""
    m = Mapper(rgb_cfg(), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
    g = torch.Generator().manual_seed(0)
    cams = torch.zeros(200, 3)
    xy = torch.rand(200, 2) * 2 - 1
    dirs = torch.cat([xy, torch.ones(200, 1)], 1)  # camera z 1: the point on z = 1 lies at t = 1
    z = torch.ones(200)
    s = torch.tensor(400.0)
    m.field.sdf = lambda p: 1.0 - p[:, 2]  # the camera side of the plane z = 1 is free space
    t = point_ray_losses(m.field, s, cams, dirs, z, m.cfg, g)
    assert float(t["points"]) == pytest.approx(0.0, abs=1e-5) and float(t["point_free"]) == 0.0
    assert float(t["point_depth"]) < 0.1  # under 6 mm
    t = point_ray_losses(m.field, s, cams, dirs, z + 0.03, m.cfg, g)
    assert float(t["points"]) == pytest.approx(0.5, rel=1e-3)
    # a slab of "inside" from z = 0.3 to 0.5: every line of sight crosses it
    m.field.sdf = lambda p: torch.where((p[:, 2] > 0.3) & (p[:, 2] < 0.5), torch.full_like(p[:, 2], -0.05),
                                        1.0 - p[:, 2])
    t = point_ray_losses(m.field, s, cams, dirs, z, m.cfg, g)
    assert float(t["point_free"]) > 0.1 and float(t["point_depth"]) > 5.0  # rendered at 0.3, 0.7 m short
    # a point past the box counts for nothing
    t = point_ray_losses(m.field, s, cams, dirs, torch.full((200,), 5.0), m.cfg, g)
    assert all(float(v) == 0.0 for v in t.values())


def test_keyframe_points_reach_the_batch_in_the_local_frame_only_without_depth():
    torch.set_num_threads(1)
    T = orbit(3)
    centre = np.array([0.2, 0.0, -0.1])
    m = Mapper(rgb_cfg(point_samples=64, w_points=1.0, w_point_free=1.0), INTR, [-1.05] * 3, [1.05] * 3,
               centre=centre, seed=0)
    rng = np.random.default_rng(0)
    pts = [np.c_[rng.uniform(-0.2, 0.2, (40, 2)), rng.uniform(0.5, 1.0, 40)].astype(np.float32) for _ in T]
    for i, Ti in enumerate(T):
        rgb, _, sem = textured_ball_room(Ti)
        m.add_keyframe(i, rgb, None, Ti, sem, points_cam=pts[i] if i else None)  # keyframe 0 has none
    m.cfg.recent_fraction = 0.0
    seen = set()
    for _ in range(12):
        b = m.sample_batch()
        kf = m._picked[0]
        i = next(k for k, v in m._keyframes.items() if v is kf)
        if i == 0:
            assert "point_z" not in b
            continue
        seen.add(i)
        assert b["point_origins"].shape == (64, 3) and b["point_dirs"].shape == (64, 3)
        world = (b["point_origins"] + b["point_z"][:, None] * b["point_dirs"]).numpy().astype(np.float64) + centre
        cam = transform_points(np.linalg.inv(T[i]), world)
        # every ray reaches one of that keyframe's points at t = its z, in the map's local frame
        d = np.abs(cam[:, None, :] - pts[i][None]).max(-1).min(1)
        assert d.max() < 1e-5
        assert np.allclose(b["point_origins"].numpy() + centre, T[i][:3, 3], atol=1e-5)
        terms = compute_losses_without_depth(m.field, m.sharpness(), b, m.cfg)
        assert {"points", "point_depth", "point_free"} <= set(terms)
    assert seen == {1, 2}
    # off: no point reaches a batch (on by default: without depth they are what fixes the surface)
    m.cfg.w_points = m.cfg.w_point_free = 0.0
    assert "point_z" not in m.sample_batch() and MappingConfig().w_points > 0
    with pytest.raises(Exception, match=r"points_cam must be \(M, 3\)"):
        m.add_keyframe(9, textured_ball_room(T[0])[0], None, T[0], points_cam=np.zeros((5, 2), np.float32))
    # with depth the points are not kept: the depth says more
    md = Mapper(MappingConfig(profile="cpu", rays_per_step=64), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
    rgb, depth, sem = textured_ball_room(T[0])
    md.add_keyframe(0, rgb, depth, T[0], sem, points_cam=pts[0])
    assert md._keyframes[0].points is None


def test_depth_smoothness_spares_planes_and_large_steps_and_pulls_small_ones():
    """Inverse depth affine in the pixels (any plane, tilted too) costs 0; a 5 % step costs half of
    the most along the rows it crosses (Geman-McClure at its scale); a 60 % step (a chair before a
    wall) costs nearly the most but is barely pulled at, against the small step's strong gradient."""
    u, v = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="xy")
    inv = 0.5 + 0.06 * u - 0.04 * v  # a steep tilted plane: 1/z affine in (u, v)
    depth = (1.0 / inv).reshape(-1)
    patches = torch.tensor([[r * 5 + c for r in range(r0, r0 + 3) for c in range(c0, c0 + 3)]
                            for r0, c0 in ((0, 0), (1, 2), (2, 1))])
    assert float(depth_smoothness(depth, patches, 0.05)) == pytest.approx(0.0, abs=1e-6)
    grads = {}
    for rel in (0.05, 0.6):
        # the right column is a step farther: each row (a, a, b) sees it, no column does
        d = torch.tensor([2.0, 2.0, 2.0 * (1 + rel)] * 3, requires_grad=True)
        cost = depth_smoothness(d, torch.arange(9)[None], 0.05)
        x2 = (1.0 / (1 + rel) - 1.0) ** 2
        assert float(cost.detach()) == pytest.approx(0.5 * x2 / (x2 + 0.05**2), rel=1e-4)
        cost.backward()
        grads[rel] = float(d.grad[2])
    assert 0 < grads[0.6] < 0.05 * grads[0.05]
    # the stepped column carries another label: no row holds one label, the columns are flat
    wall, chair = [0, 255, 0], [255, 0, 255]
    labels = torch.tensor([wall, wall, chair] * 3, dtype=torch.float32)
    d = torch.tensor([2.0, 2.0, 2.1] * 3)
    assert float(depth_smoothness(d, torch.arange(9)[None], 0.05, labels)) == 0.0
    assert float(depth_smoothness(d, torch.arange(9)[None], 0.05, torch.tensor([wall] * 9, dtype=torch.float32))) > 0.2
    assert float(depth_smoothness(d, torch.arange(9)[None], 0.05, torch.zeros(9, 3))) == 0.0  # unlabelled


def test_patch_rays_reach_the_batch_and_its_smoothness_term():
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    idx = patch_pixels(50, INTR.width, INTR.height, 8, torch.device("cpu"), g).view(50, 3, 3)
    u, v = idx % INTR.width, idx // INTR.width
    assert (u[:, :, 1:] - u[:, :, :-1] == 8).all() and (v[:, 1:, :] - v[:, :-1, :] == 8).all()
    assert (v[:, :, 1:] == v[:, :, :-1]).all() and (u[:, 1:, :] == u[:, :-1, :]).all()
    assert int(idx.max()) < INTR.width * INTR.height and int(idx.min()) >= 0
    T = orbit(2)
    m = Mapper(rgb_cfg(patch_ray_fraction=0.5, patch_stride_px=3, w_depth_smooth=0.1, keyframes_per_step=2,
                       w_multiview=0.0),
               INTR, [-1.05] * 3, [1.05] * 3, seed=0)
    for i, Ti in enumerate(T):
        rgb, _, sem = textured_ball_room(Ti)
        m.add_keyframe(i, rgb, None, Ti, sem)
    m.step(1)  # the box initialisation: a surface on every ray, so depths differ
    b = m.sample_batch()
    pi = b["patch_index"]
    assert pi.shape == (2 * 7, 9)  # 128 rays a keyframe, 64 of them for 7 patches of 9
    # each patch's rays are one keyframe's 3x3 pixels 3 px apart: their directions say so
    d = b["dirs"][pi]
    rot = {id(kf): torch.from_numpy(np.asarray(T[i])[:3, :3]).float() for i, kf in m._keyframes.items()}
    assert (pi[:7] < 128).all() and (pi[7:] >= 128).all()
    for k in range(pi.shape[0]):
        dc = (d[k] @ rot[id(m._picked[0 if k < 7 else 1])]).view(3, 3, 3)  # camera frame, z 1
        assert torch.allclose(dc[:, 1:, 0] - dc[:, :-1, 0], torch.tensor(3 / INTR.fx), atol=1e-4)
        assert torch.allclose(dc[1:, :, 1] - dc[:-1, :, 1], torch.tensor(3 / INTR.fy), atol=1e-4)
    terms = m.losses(b)
    assert float(terms["depth_smooth"].detach()) > 0
    m.cfg.smooth_after = m.iterations + 1  # not yet
    assert "patch_index" not in m.sample_batch()
    m.cfg.smooth_after, m.cfg.w_depth_smooth = 0, 0.0
    assert "patch_index" not in m.sample_batch()
    with pytest.raises(ValueError, match="patch_ray_fraction"):
        rgb_cfg(patch_ray_fraction=1.5)


def test_sparse_points_bring_the_surface_to_where_they_are():
    """The tiny ball room with 30 noisy (5 mm) surface points a view: after 150 iterations the SDF at
    the true surface is much nearer 0 than without them, at the same iterations and seed."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(1)
    surface = []  # true surface points (world), for scoring

    def build(with_points):
        m = Mapper(rgb_cfg(w_points=1.0, w_point_free=1.0), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
        for i, T in enumerate(orbit(8)):
            rgb, depth, sem = textured_ball_room(T)
            pick = np.random.default_rng(i).choice(depth.size, 30, replace=False)
            v, u = np.unravel_index(pick, depth.shape)
            z = depth[v, u]
            cam = np.stack([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z], 1)
            if with_points:
                surface.append(transform_points(T, cam))
            noisy = cam + np.random.default_rng(100 + i).normal(0, 0.005, cam.shape)
            m.add_keyframe(i, rgb, None, T, sem, points_cam=noisy.astype(np.float32) if with_points else None)
        m.step(150)
        return m

    with_pts = build(True)
    without = build(False)
    probe = np.concatenate(surface)[rng.choice(240, 120, replace=False)]
    e_with, e_without = np.abs(with_pts.sdf(probe)).mean(), np.abs(without.sdf(probe)).mean()
    assert e_with < 0.02 and e_with < 0.5 * e_without, (e_with, e_without)


class _NoDepth:
    """A posed sequence whose depth is all zeros (a colour-only recording)."""

    intrinsics = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
    has_poses = True

    def __len__(self):
        return 20

    def __getitem__(self, i):
        return RGBDFrame(index=i, timestamp=float(i), rgb=np.zeros((48, 64, 3), np.uint8),
                         depth=np.zeros((48, 64), np.float32), T_world_cam=np.eye(4))


def test_map_offline_needs_depth_unless_told_otherwise(tmp_path, capsys, monkeypatch, map_offline):
    tool = map_offline
    monkeypatch.setattr(tool, "open_posed_dataset", lambda args: _NoDepth())
    rc = tool.main(["--dataset", "mine/colour_only", "--output", str(tmp_path / "x"), "--no-progress"])
    assert rc == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("[map_offline]")]
    assert len(err) == 1 and err[0].startswith("map_offline: error: dataset 'mine/colour_only' has no depth")
    assert "use_depth=false" in err[0]
    assert tool.parse_bounds("-1,-2,-3,1,2,3")[1].tolist() == [1.0, 2.0, 3.0]
    for bad in ("1,2,3", "0,0,0,1,1,0", "a,b,c,d,e,f"):
        with pytest.raises(Exception, match="--bounds"):
            tool.parse_bounds(bad)


@pytest.mark.slow
def test_map_offline_without_depth_reports_a_scale_aligned_depth(tmp_path, map_offline):
    tool = map_offline
    out = tmp_path / "run"
    rc = tool.main(["--dataset", "synthetic/small", "--minutes", "0.5", "--max-iterations", "30", "--output",
                    str(out), "--eval-every", "25", "--grids", "0", "--mesh-voxel", "0.1", "--no-progress",
                    "--mapping", "use_depth=false"])
    assert rc == 0
    import json

    m = json.loads((out / "metrics.json").read_text())
    h = m["heldout"]
    assert h["depth_aligned"] == "scale" and "depth_scale" in h and "depth_l1_unaligned_cm" in h
    assert m["run"]["mapping"]["use_depth"] is False and m["run"]["mapping"]["w_depth"] == 0.0


def test_multiview_ncc_is_least_at_the_true_depth_and_pulls_toward_it():
    """Two views of the textured ball room: the patches' points at their true depths agree in both
    views (cost near 0) where the source sees them; pushed 10 % off they do not, and the cost's
    gradient points back."""
    torch.set_num_threads(1)
    T_ref, T_src = look_at(np.array([0.7, 0.1, 0.0]), np.zeros(3)), look_at(np.array([0.62, 0.12, 0.2]), np.zeros(3))
    rgb_r, depth_r, _ = textured_ball_room(T_ref)
    rgb_s, depth_s, _ = textured_ball_room(T_src)
    h, w = INTR.height, INTR.width
    gray_r = blurred_gray(torch.from_numpy(rgb_r.reshape(-1, 3)), h, w, 1.0)
    gray_s = blurred_gray(torch.from_numpy(rgb_s.reshape(-1, 3)), h, w, 1.0)
    assert gray_r.shape == (h * w,) and 0.0 <= float(gray_r.min()) and float(gray_r.max()) <= 1.0
    g = torch.Generator().manual_seed(0)
    pix = patch_pixels(400, w, h, 3, torch.device("cpu"), g).view(-1, 9)
    u, v = (pix % w).float(), (pix // w).float()
    z = torch.from_numpy(depth_r.reshape(-1))[pix]
    rays = torch.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, torch.ones_like(u)], -1)
    R = torch.from_numpy(T_ref[:3, :3]).float()
    o = torch.from_numpy(T_ref[:3, 3]).float()
    T_cam_local = torch.from_numpy(np.linalg.inv(T_src)[:3]).float()[None]
    # keep the patches of one surface that the source sees (not behind the ball from there)
    pc = (o + (z[..., None] * rays) @ R.T) @ T_cam_local[0, :, :3].T + T_cam_local[0, :, 3]
    us = (INTR.fx * pc[..., 0] / pc[..., 2] + INTR.cx).round().long().clamp(0, w - 1)
    vs = (INTR.fy * pc[..., 1] / pc[..., 2] + INTR.cy).round().long().clamp(0, h - 1)
    seen = ((torch.from_numpy(depth_s)[vs, us] - pc[..., 2]).abs() < 0.03).all(-1)
    keep = seen & (z.amax(-1) < 1.15 * z.amin(-1))
    assert int(keep.sum()) > 50
    pix, z, rays = pix[keep], z[keep], rays[keep]
    intr = torch.tensor([INTR.fx, INTR.fy, INTR.cx, INTR.cy, w, h], dtype=torch.float32)
    src = torch.zeros(pix.shape[0], 2, dtype=torch.int64)
    src[:, 1] = -1  # one source only

    def cost(depth):
        pts = o + (depth[..., None] * rays) @ R.T
        return multiview_ncc(pts, gray_r[pix], src, gray_s[None], T_cam_local, intr, 0.01)

    c_true = float(cost(z))
    assert c_true < 0.05
    off = (z * 1.1).requires_grad_(True)
    c_off = cost(off)
    assert float(c_off.detach()) > 5 * c_true
    c_off.backward()
    # a step against the gradient brings the depths back toward the truth
    assert float((off.grad * (off.detach() - z)).sum()) > 0
    # without a source a patch counts for nothing: no cost, no gradient
    assert float(multiview_ncc(o + (z[..., None] * rays) @ R.T, gray_r[pix], torch.full_like(src, -1), gray_s[None],
                               T_cam_local, intr, 0.01)) == 0.0


def test_multiview_patches_reach_the_batch_and_its_term():
    torch.set_num_threads(1)
    T = orbit(6)
    m = Mapper(rgb_cfg(patch_ray_fraction=0.5, patch_stride_px=2, w_multiview=0.5, multiview_sources=2,
                       multiview_max_angle_deg=70.0), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
    for i, Ti in enumerate(T):
        rgb, _, sem = textured_ball_room(Ti)
        m.add_keyframe(i, rgb, None, Ti, sem)
    m.step(1)
    b = m.sample_batch()
    p_n = b["patch_index"].shape[0]
    assert b["mv_ref_gray"].shape == (p_n, 9) and b["mv_src"].shape == (p_n, 2)
    k = b["mv_src_gray"].shape[0]
    assert b["mv_T_cam_local"].shape == (k, 3, 4) and b["mv_src_gray"].shape[1] == INTR.width * INTR.height
    # orbit(6) is 60 degrees apart: the two neighbours of the picked camera are its sources, never itself
    picked = m._picked[0]
    assert [id(s) for s in m._sources(picked)] != [] and all(s is not picked for s in m._sources(picked))
    assert len(m._sources(picked)) == 2
    terms = m.losses(b)
    assert 0 < float(terms["multiview"].detach()) <= 0.5
    terms["total"].backward()
    m.cfg.multiview_after = m.iterations + 1  # not yet, and no smoothness either: no patches
    assert "patch_index" not in m.sample_batch() and "mv_src" not in m.sample_batch()
    with pytest.raises(ValueError, match="multiview_sources"):
        rgb_cfg(multiview_sources=0)
