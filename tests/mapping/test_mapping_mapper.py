"""Mapper: keyframe bookkeeping, input checks, schedules, a tiny scene converging, queries, local frame."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from semslam.config.typed import from_dict
from semslam.errors import ConfigError, SemslamError
from semslam.geometry import Intrinsics, look_at, make_T
from semslam.mapping.config import PROFILES, MappingConfig
from semslam.mapping.mapper import (
    Mapper,
    MapperError,
    compute_losses,
    depth_edge_pixels,
    keyframe_weights,
    lr_at,
    pose_correction,
    rare_label_pixels,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ball_room import cast_ball_room

INTR = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)


def cast(T, half=1.0, c=np.zeros(3), r=0.35):
    """Analytic RGB-D-semantics of a ball inside a box room [-half, half]^3."""
    t, p, ball = cast_ball_room(T, INTR, half, c, r)
    rgb = np.where(ball[:, None], [220, 60, 60], (128 + 100 * np.sin(3 * p)).clip(0, 255)).astype(np.uint8)
    sem = np.where(ball[:, None], [255, 0, 0], [0, 0, 255]).astype(np.uint8)
    sem[::7] = 0  # some unknown (black) pixels
    h, w = INTR.height, INTR.width
    return rgb.reshape(h, w, 3), t.reshape(h, w).astype(np.float32), sem.reshape(h, w, 3)


def poses(n=6):
    return [
        look_at(np.array([0.7 * np.cos(a), 0.1, 0.7 * np.sin(a)]), np.zeros(3))
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False)
    ]


def small_cfg(**kw) -> MappingConfig:
    base = dict(
        profile="cpu",
        rays_per_step=256,
        hash_levels=8,
        hash_log2_table_size=12,
        hash_finest_resolution=96,
        n_uniform=8,
        n_band=12,
        lr_warmup_iters=10,
        recent_fraction=0.0,
        render_coarse_samples=48,
        render_fine_samples=16,
    )
    base.update(kw)
    return MappingConfig(**base)


def make_mapper(n_kf=6, centre=(0.0, 0.0, 0.0), **kw) -> Mapper:
    m = Mapper(small_cfg(**kw), INTR, [-1.05] * 3, [1.05] * 3, centre=centre, seed=0)
    for i, T in enumerate(poses(n_kf)):
        rgb, d, s = cast(T)
        m.add_keyframe(i, rgb, d, T, s)
    return m


def test_keyframe_bookkeeping():
    m = make_mapper(3)
    assert m.keyframe_ids == [0, 1, 2]
    T = poses(3)[0].copy()
    T[0, 3] += 0.1
    m.update_pose(1, T)
    np.testing.assert_allclose(m.keyframe_pose(1), T)
    m.remove_keyframe(0)
    assert m.keyframe_ids == [1, 2]
    with pytest.raises(MapperError, match="keyframe 0 is not in the map"):
        m.update_pose(0, T)
    with pytest.raises(MapperError, match="already"):
        m.add_keyframe(1, *cast(T)[:2], T)


def test_bad_inputs_raise_clear_errors():
    m = Mapper(small_cfg(), INTR, [-1] * 3, [1] * 3)
    rgb, d, s = cast(poses(1)[0])
    T = poses(1)[0]
    with pytest.raises(MapperError, match=r"rgb must be \(48, 64, 3\) uint8"):
        m.add_keyframe(0, rgb.astype(np.float32), d, T)
    with pytest.raises(MapperError, match="depth must be"):
        m.add_keyframe(0, rgb, d[:10], T)
    with pytest.raises(MapperError, match="semantic_rgb must be"):
        m.add_keyframe(0, rgb, d, T, s[..., :2])
    with pytest.raises(SemslamError, match="not a rigid"):
        m.add_keyframe(0, rgb, d, np.eye(4) * 2)
    with pytest.raises(MapperError, match="no keyframes"):
        m.step(1)
    with pytest.raises(MapperError, match=r"\(N, 3\)"):
        m.sdf(np.zeros((4, 2)))
    with pytest.raises(MapperError, match="floating point"):
        m.sdf(np.zeros((4, 3), dtype=np.int64))
    with pytest.raises(MapperError, match="unknown device"):
        Mapper(small_cfg(), INTR, [-1] * 3, [1] * 3, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(MapperError, match="no CUDA"):
            Mapper(small_cfg(), INTR, [-1] * 3, [1] * 3, device="cuda")
    with pytest.raises(MapperError, match="bounds"):
        Mapper(small_cfg(), INTR, [0, 0, 0], [1, 1, 0])


def test_profiles_resolve():
    cpu = MappingConfig().resolved("cpu")
    assert cpu.profile == "cpu" and cpu.hash_log2_table_size == 16
    paper = MappingConfig().resolved("cuda")
    assert paper.profile == "paper" and (
        paper.hash_levels,
        paper.hash_log2_table_size,
        paper.hash_features_per_level,
    ) == (16, 19, 2)
    # explicit values win over the profile
    assert MappingConfig(profile="paper", rays_per_step=7).resolved("cpu").rays_per_step == 7
    # a profile is an overlay: it names only fields whose value differs from the dataclass default
    defaults = MappingConfig()
    assert PROFILES["cpu"] == {} and MappingConfig(profile="cpu").resolved("cuda") == cpu
    assert PROFILES["paper"] and all(getattr(defaults, k) != v for k, v in PROFILES["paper"].items())


def test_schedules():
    cfg = MappingConfig(lr=1e-2, lr_warmup_iters=100, lr_decay_iters=1000, lr_decay_factor=0.1, lr_min=1e-5)
    assert lr_at(cfg, 0) == pytest.approx(1e-4)
    assert lr_at(cfg, 99) == pytest.approx(1e-2)
    assert lr_at(cfg, 1100) == pytest.approx(1e-3)
    assert lr_at(cfg, 10**6) == pytest.approx(1e-5)
    w = keyframe_weights(10, recent_window=2, recent_fraction=0.5)
    assert w.sum() == pytest.approx(1.0)
    assert w[-1] == pytest.approx(0.05 + 0.25) and w[0] == pytest.approx(0.05)
    np.testing.assert_allclose(keyframe_weights(4, 5, 0.0), 0.25)
    # focused (keyframes a loop closure moved, learnt again): their share replaces the newest's
    w = keyframe_weights(10, recent_window=2, recent_fraction=0.5, focus=np.array([0, 3, 4, 5]))
    assert w.sum() == pytest.approx(1.0)
    assert w[0] == pytest.approx(0.05 + 0.125) and w[9] == pytest.approx(0.05) and w[1] == pytest.approx(0.05)
    np.testing.assert_allclose(keyframe_weights(4, 2, 0.5, focus=np.array([], dtype=np.int64)),
                               keyframe_weights(4, 2, 0.5))


def test_final_refinement_anneals_the_rate_to_lr_final():
    cfg = MappingConfig(lr=1e-2, lr_warmup_iters=100, lr_decay_iters=1000, lr_decay_factor=0.1, lr_min=1e-5,
                        lr_final=1e-4)
    start = lr_at(cfg, 500)
    # before the refinement nothing changes; over it the rate falls geometrically to lr_final
    assert lr_at(cfg, 499, (500, 200)) == lr_at(cfg, 499)
    assert lr_at(cfg, 500, (500, 200)) == pytest.approx(start)
    assert lr_at(cfg, 600, (500, 200)) == pytest.approx((start * 1e-4) ** 0.5)
    assert lr_at(cfg, 700, (500, 200)) == pytest.approx(1e-4)
    assert lr_at(cfg, 5000, (500, 200)) == pytest.approx(1e-4)  # then it holds
    # a schedule already at or below lr_final goes on as it was
    assert lr_at(cfg, 10**6, (10**6 - 5, 100)) == pytest.approx(1e-5)
    # the mapper: anneal(n) starts it at its own iteration count; the last step runs at lr_final
    m = make_mapper(2, lr_warmup_iters=2, lr_final=1e-3)
    m.step(3)
    m.anneal(4)
    rates = [m.step(1).lr for _ in range(5)]
    assert rates[0] == pytest.approx(lr_at(m.cfg, 3)) and rates[0] > 5e-3
    assert all(a > b for a, b in zip(rates[:4], rates[1:4]))
    assert rates[4] == pytest.approx(1e-3)
    m.anneal(0)  # no refinement: the schedule again
    assert m.step(1).lr == pytest.approx(lr_at(m.cfg, 8))
    with pytest.raises(ValueError, match="iterations >= 0"):
        m.anneal(-1)
    with pytest.raises(ValueError, match="lr_final"):
        MappingConfig(lr_final=0.0)


def test_recent_keyframes_are_picked_more_often():
    m = make_mapper(6, recent_window=2, recent_fraction=0.8)
    counts = {}
    ids = m.keyframe_ids
    for _ in range(600):
        kf = m._pick_keyframes()[0]
        k = [i for i in ids if m._keyframes[i] is kf][0]
        counts[k] = counts.get(k, 0) + 1
    assert counts[5] + counts[4] > 0.75 * 600
    assert counts.get(0, 0) > 0
    # once the stream has ended (the app's final refinement) every keyframe is picked alike
    m.recent_fraction = 0.0
    counts = {}
    for _ in range(600):
        kf = m._pick_keyframes()[0]
        k = [i for i in ids if m._keyframes[i] is kf][0]
        counts[k] = counts.get(k, 0) + 1
    assert counts[5] + counts[4] < 0.45 * 600 and min(counts.get(k, 0) for k in ids) > 50
    # relearning the keyframes a loop closure moved: the recent share goes to them, not the newest
    m.recent_fraction = 0.8
    m.focus_ids = {ids[0], ids[1], 999}  # an id the mapper no longer holds is ignored
    counts = {}
    for _ in range(600):
        kf = m._pick_keyframes()[0]
        k = [i for i in ids if m._keyframes[i] is kf][0]
        counts[k] = counts.get(k, 0) + 1
    assert counts.get(ids[0], 0) + counts.get(ids[1], 0) > 0.75 * 600
    assert counts.get(ids[5], 0) < 0.1 * 600


def test_tiny_scene_converges_and_renders():
    torch.set_num_threads(1)
    m = make_mapper(6)
    first = m.step(1)
    m.step(199)
    last = m.step(20)
    assert m.iterations == 220
    assert last.loss < first.loss / 5, (first, last)
    assert set(last.terms) == {"color", "depth", "semantic", "sdf", "free_space"}
    # a held-out view between two keyframes, a little higher
    a = np.pi / 6
    T = look_at(np.array([0.6 * np.cos(a), 0.0, 0.6 * np.sin(a)]), np.zeros(3))
    rgb, depth, sem = cast(T)
    out = m.render(T)
    assert out["rgb"].dtype == np.uint8 and out["rgb"].shape == (48, 64, 3)
    assert out["depth"].dtype == np.float32 and out["normal"].shape == (48, 64, 3)
    assert out["semantic_rgb"].shape == (48, 64, 3) and out["acc"].shape == (48, 64)
    hit = out["depth"] > 0
    assert hit.mean() > 0.9
    assert np.median(np.abs(out["depth"][hit] - depth[hit])) < 0.05
    # the ball is rendered red in the semantic colour, the walls blue
    ball = (sem[..., 0] == 255) & hit
    assert ball.sum() > 20
    assert (out["semantic_rgb"][ball][:, 0] > 128).mean() > 0.8
    # queries: free space in front of the ball is positive, its surface near zero
    sdf = m.sdf(np.array([[0.0, 0.0, 0.6], [0.0, 0.0, 0.35]]))
    assert sdf[0] > 0.03 and abs(sdf[1]) < 0.05
    col = m.color(torch.zeros(2, 3, dtype=torch.float64))
    assert isinstance(col, torch.Tensor) and col.shape == (2, 3)


def test_local_frame_gives_the_same_map():
    """A mapper centred elsewhere sees the same world: identical training, identical world queries."""
    a = make_mapper(3)
    b = make_mapper(3, centre=(0.4, -0.3, 0.2))
    a.step(5)
    b.step(5)
    pts = np.random.default_rng(0).uniform(-0.9, 0.9, (50, 3))
    np.testing.assert_allclose(a.sdf(pts), b.sdf(pts), atol=2e-4)


def test_optional_terms_and_several_keyframes_per_step():
    m = make_mapper(3, w_eikonal=0.1, keyframes_per_step=3, rays_per_step=100, sharpness_mode="scheduled",
                    sharpness=50.0, sharpness_final=500.0, sharpness_iters=4)
    st = m.step(4)
    assert "eikonal" in st.terms and st.terms["eikonal"] > 0
    assert st.rays == 400 and st.samples == 400 * 20
    assert st.sharpness == pytest.approx(500.0)
    # without semantics on any keyframe the semantic term is skipped, not NaN
    m2 = Mapper(small_cfg(), INTR, [-1.05] * 3, [1.05] * 3)
    T = poses(1)[0]
    rgb, d, _ = cast(T)
    m2.add_keyframe(0, rgb, d, T)
    st2 = m2.step(2)
    assert np.isfinite(st2.loss) and st2.terms.get("semantic", 0.0) == 0.0


def test_robust_semantic_loss_outvotes_labels_wrong_in_a_minority_of_views():
    """Two of six keyframes call the ball green: L2 learns a red-green blend, the robust loss the
    majority's red (after its L2 warm start)."""
    torch.set_num_threads(1)
    a = np.pi / 6
    T_view = look_at(np.array([0.6 * np.cos(a), 0.0, 0.6 * np.sin(a)]), np.zeros(3))
    _, _, sem_view = cast(T_view)
    ball = sem_view[..., 0] == 255
    median = {}
    for loss in ("l2", "robust"):
        m = Mapper(small_cfg(semantic_loss=loss, semantic_robust_after=200), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
        for i, T in enumerate(poses(6)):
            rgb, d, s = cast(T)
            if i in (1, 4):
                s = s.copy()
                s[s[..., 0] == 255] = (0, 255, 0)
            m.add_keyframe(i, rgb, d, T, s)
        m.step(350)
        out = m.render(T_view)["semantic_rgb"][ball].astype(np.float64) / 255.0
        median[loss] = np.median(out, axis=0)
    assert median["robust"][0] > 0.9 and median["robust"][1] < 0.05, median
    assert median["l2"][1] > 0.15, median  # the blend: a third of the views said green
    for bad in (dict(semantic_loss="l1"), dict(semantic_robust_scale=0.0), dict(semantic_robust_after=-1)):
        with pytest.raises(ValueError, match="semantic_robust|semantic_loss"):
            MappingConfig(**bad)


def test_pose_correction_is_a_rodrigues_rotation_and_a_translation():
    w, tau = np.array([0.02, -0.05, 0.03]), np.array([0.1, -0.2, 0.3])
    C = pose_correction(torch.tensor(np.r_[w, tau], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(C[:3, :3], Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(C[:3, 3], tau)
    np.testing.assert_allclose(C[3], [0, 0, 0, 1])
    # at zero: the identity, with the derivative of a rotation vector (d R[2, 1] / d w_x = 1)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    R = pose_correction(xi)
    np.testing.assert_allclose(R.detach().numpy(), np.eye(4))
    R[2, 1].backward()
    np.testing.assert_allclose(xi.grad.numpy(), [1, 0, 0, 0, 0, 0], atol=1e-9)


def test_pose_refinement_moves_a_perturbed_keyframe_back_and_keeps_the_first_fixed():
    """Keyframe 3 is given a pose 4 cm and 2 degrees off: with ``pose_lr`` the mapper pulls it most
    of the way back; the first keyframe (the gauge) and every pose with ``pose_lr = 0`` stay as given."""
    torch.set_num_threads(1)
    truth = poses(6)
    off = make_T(Rotation.from_rotvec([0.0, np.radians(2.0), 0.0]).as_matrix(), [0.04, -0.02, 0.0])
    given = [T if i != 3 else T @ off for i, T in enumerate(truth)]

    def err(T, T_true):
        return np.linalg.norm(T[:3, 3] - T_true[:3, 3])

    for lr in (0.0, 2e-3):
        m = Mapper(small_cfg(pose_lr=lr, pose_after=100), INTR, [-1.05] * 3, [1.05] * 3, seed=0)
        for i, (T, T_true) in enumerate(zip(given, truth)):
            rgb, d, s = cast(T_true)  # images from the true pose
            m.add_keyframe(i, rgb, d, T, s)
        m.step(400)
        if lr == 0.0:
            for i, T in enumerate(given):
                np.testing.assert_array_equal(m.keyframe_pose(i), T)
            continue
        np.testing.assert_array_equal(m.keyframe_pose(0), given[0])
        before, after = err(given[3], truth[3]), err(m.keyframe_pose(3), truth[3])
        assert after < 0.4 * before, (before, after)
        for i in (1, 2, 4, 5):  # correct poses stay within about a pixel (1.75 cm at 0.7 m here)
            assert err(m.keyframe_pose(i), truth[i]) < 0.025
        m.update_pose(3, truth[3])  # a new pose from the tracker replaces the correction
        np.testing.assert_array_equal(m.keyframe_pose(3), truth[3])
    with pytest.raises(ValueError, match="pose_lr"):
        MappingConfig(pose_lr=-1.0)


def test_depth_edge_pixels_and_edge_weighted_ray_sampling():
    """A depth step at column 32: its edge pixels are the columns within the radius of it, and
    ``edge_ray_fraction`` of the rays come from them."""
    h, w = INTR.height, INTR.width
    depth = np.where(np.arange(w)[None, :] < 32, 1.0, 2.0).astype(np.float32).repeat(h, 0)
    depth[:, 5] = 0.0  # an invalid column is no edge
    cols = np.unique(depth_edge_pixels(depth, jump=0.1, radius=3) % w)
    np.testing.assert_array_equal(cols, np.arange(29, 35))
    assert len(depth_edge_pixels(np.ones((h, w), np.float32), 0.1, 3)) == 0
    share = {}
    for frac in (0.0, 0.5):
        m = Mapper(small_cfg(edge_ray_fraction=frac, rays_per_step=2000), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), depth, np.eye(4))
        d = m.sample_batch()["dirs"].numpy()
        u = np.rint(INTR.fx * d[:, 0] / d[:, 2] + INTR.cx)
        share[frac] = float(((u >= 29) & (u <= 34)).mean())
    assert share[0.0] < 0.15 and share[0.5] > 0.5, share
    with pytest.raises(ValueError, match="edge_ray_fraction"):
        MappingConfig(edge_ray_fraction=1.0)


def test_rare_label_pixels_and_rare_label_ray_sampling():
    """A ball's label covers 2 % of the keyframe: its pixels are the rare ones (never the unknown
    black ones, however few), and ``rare_label_ray_fraction`` of the rays come from them."""
    h, w = INTR.height, INTR.width
    sem = np.zeros((h, w, 3), np.uint8)
    sem[:, :] = (0, 0, 255)  # wall
    sem[20:28, 30:37] = (255, 0, 0)  # a ball: 56 of 3072 pixels
    sem[0, :3] = 0  # three unknown pixels
    rare = rare_label_pixels(sem, 0.05)
    ball = np.zeros((h, w), bool)
    ball[20:28, 30:37] = True
    np.testing.assert_array_equal(rare, np.flatnonzero(ball))
    assert len(rare_label_pixels(sem, 0.01)) == 0
    share = {}
    for frac in (0.0, 0.3):
        m = Mapper(small_cfg(rare_label_ray_fraction=frac, rays_per_step=2000), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), np.ones((h, w), np.float32), np.eye(4), sem)
        b = m.sample_batch()
        share[frac] = float((b["sem"][:, 0] > 0.5).float().mean())
    assert share[0.0] < 0.05 and 0.28 < share[0.3] < 0.36, share
    with pytest.raises(ValueError, match="rare_label_ray_fraction"):
        MappingConfig(rare_label_ray_fraction=0.6, edge_ray_fraction=0.5)


def test_sparse_depth_draws_its_share_of_uniform_rays_from_valid_pixels_dense_depth_as_before():
    """70 % of a keyframe's depth zeroed at random: with ``depth_ray_share`` 0.7 about 70 % of its
    uniform rays carry depth (not 30 %), and the holes keep colour rays; a dense keyframe's batch
    is the very batch of a mapper without the rule."""
    h, w = INTR.height, INTR.width
    rng = np.random.default_rng(0)
    sparse = np.where(rng.random((h, w)) < 0.7, 0.0, 2.0).astype(np.float32)
    base = dict(edge_ray_fraction=0.0, rare_label_ray_fraction=0.0, rays_per_step=3000)
    share = {}
    for target in (0.0, 0.7):
        m = Mapper(small_cfg(depth_ray_share=target, **base), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), sparse, np.eye(4))
        share[target] = float((m.sample_batch()["depth"] > 0).float().mean())
    assert 0.26 < share[0.0] < 0.34 and 0.66 < share[0.7] < 0.74, share
    assert share[0.7] < 0.95  # the holes still get colour rays
    batches = []
    for target in (0.0, 0.7):
        m = Mapper(small_cfg(depth_ray_share=target, **base), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), np.full((h, w), 2.0, np.float32), np.eye(4))
        batches.append(m.sample_batch())
    for k in ("origins", "dirs", "depth", "t"):
        assert torch.equal(batches[0][k], batches[1][k]), k
    with pytest.raises(ValueError, match="depth_ray_share"):
        MappingConfig(depth_ray_share=1.5)


def test_mined_samples_go_to_a_surface_in_front_of_the_measured_depth():
    """A thin spurious slab at z = 1 in front of a wall measured at z = 2: the mined samples of the
    rays whose (jittered) march comes near it sit within a march bin of it; with no violation they
    spread over the ray."""
    h, w = INTR.height, INTR.width
    depth = np.full((h, w), 2.0, np.float32)
    counts = {}
    for name, sdf in {"slab": lambda p: (p[:, 2] - 1.0).abs() - 0.01, "clean": lambda p: 2.0 - p[:, 2]}.items():
        m = Mapper(small_cfg(mined_samples=6, mined_rays="all", mining_march=32, rays_per_step=300), INTR,
                   [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), depth, np.eye(4))
        m.field.sdf = sdf  # an analytic field: the march only queries the SDF
        t = m.sample_batch()["t"]
        assert t.shape == (300, 8 + 12 + 6)
        assert torch.all(t[:, 1:] >= t[:, :-1])  # still sorted
        counts[name] = ((t > 0.9) & (t < 1.1)).sum(1).float()
    assert (counts["slab"] >= 6).float().mean() > 0.8, counts["slab"]
    assert counts["clean"].mean() < 2.0, counts["clean"].mean()
    with pytest.raises(ValueError, match="mined_samples"):
        MappingConfig(mined_samples=-1)


def test_mined_samples_on_edge_rays_only_take_the_place_of_uniform_ones():
    """``mined_rays: edges``: a depth step at the image's middle column and a spurious slab at z = 1
    in front of both walls. Only the rays drawn from the step's pixels get mined samples (at the
    slab), in the place of uniform ones: every ray keeps n_uniform + n_band samples."""
    h, w = INTR.height, INTR.width
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, w // 2:] = 2.5
    m = Mapper(small_cfg(mined_samples=6, mined_rays="edges", edge_ray_fraction=0.3, rare_label_ray_fraction=0.0,
                         rays_per_step=400), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
    m.add_keyframe(0, np.full((h, w, 3), 128, np.uint8), depth, np.eye(4))
    m.field.sdf = lambda p: (p[:, 2] - 1.0).abs() - 0.01  # an analytic field: the march only queries the SDF
    b = m.sample_batch()
    t = b["t"]
    assert t.shape == (400, 8 + 12)
    assert torch.all(t[:, 1:] >= t[:, :-1])
    u = INTR.fx * b["dirs"][:, 0] / b["dirs"][:, 2] + INTR.cx  # the rays' pixel columns (identity pose)
    near_step = (u - (w // 2 - 0.5)).abs() <= m.cfg.edge_radius_px + 1
    at_slab = ((t > 0.9) & (t < 1.1)).sum(1)
    edge_rays = at_slab >= 6
    assert 0.25 < edge_rays.float().mean() < 0.4, edge_rays.float().mean()  # about edge_ray_fraction
    assert bool(torch.all(near_step[edge_rays]))
    assert at_slab[~near_step].float().mean() < 2.0  # uniform rays: as without mining
    assert MappingConfig(mined_samples=8, n_uniform=6).edges_mined == 4  # two uniform samples stay
    with pytest.raises(ValueError, match="mined_rays"):
        MappingConfig(mined_rays="some")


def test_rays_leaving_the_box_before_their_surface_teach_free_space_only():
    """A wall at z = 2 seen through a box that ends at z = 1 (a subspace network whose keyframe looks
    at the next cube's wall): those rays are flagged as exiting and give no colour, depth or label
    loss, only free space; the same rays in a box that holds the wall give all of them."""
    h, w = INTR.height, INTR.width
    depth = np.full((h, w), 2.0, np.float32)
    sem = np.zeros((h, w, 3), np.uint8)
    sem[...] = (200, 10, 10)
    losses = {}
    for name, hi_z in (("short", 1.0), ("holds", 3.0)):
        m = Mapper(small_cfg(rays_per_step=256), INTR, [-3.0, -3.0, -3.0], [3.0, 3.0, hi_z], seed=0)
        m.add_keyframe(0, np.full((h, w, 3), 250, np.uint8), depth, np.eye(4), semantic_rgb=sem)
        batch = m.sample_batch()
        assert bool(batch["exits"].all()) == (name == "short") and (name == "short" or not batch["exits"].any())
        losses[name] = {k: float(v.detach()) for k, v in compute_losses(m.field, m.sharpness(), batch, m.cfg).items()}
    short, holds = losses["short"], losses["holds"]
    for term in ("color", "depth", "semantic"):
        assert short.get(term, 0.0) == 0.0 and holds[term] > 0.0, (term, short, holds)
    assert short["free_space"] > 0.0


def test_pixels_without_depth_give_no_colour_or_label_unless_asked():
    """Half the keyframe has no depth reading (0: beyond the sensor's range): with the default
    ``invalid_depth=ignore`` those rays give no loss (their colour would need a surface somewhere
    along them: floaters), with ``color`` their colour and label are fitted as before."""
    h, w = INTR.height, INTR.width
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, : w // 2] = 0.0
    rgb = np.full((h, w, 3), 250, np.uint8)
    rgb[:, : w // 2] = 10  # the far region's own colour: fitted only with 'color'
    sem = np.zeros((h, w, 3), np.uint8)
    sem[...] = (200, 10, 10)
    losses = {}
    for mode in ("ignore", "color"):
        m = Mapper(small_cfg(rays_per_step=512, invalid_depth=mode), INTR, [-3.0] * 3, [3.0] * 3, seed=0)
        m.add_keyframe(0, rgb, depth, np.eye(4), semantic_rgb=sem)
        batch = m.sample_batch()
        holes = batch["depth"] == 0
        assert 0.3 < float(holes.float().mean()) < 0.7
        # the same batch with only the rays that have depth: what 'ignore' must equal
        kept = {k: (v[~holes] if v.ndim and v.shape[0] == holes.shape[0] else v) for k, v in batch.items()}
        full = {k: float(v.detach()) for k, v in compute_losses(m.field, m.sharpness(), batch, m.cfg).items()}
        only = {k: float(v.detach()) for k, v in compute_losses(m.field, m.sharpness(), kept, m.cfg).items()}
        losses[mode] = (full, only)
    full, only = losses["ignore"]
    for term in ("color", "semantic", "depth"):
        assert full[term] == pytest.approx(only[term], rel=1e-4), (term, full, only)
    full, only = losses["color"]
    assert full["color"] != pytest.approx(only["color"], rel=1e-3)
    with pytest.raises(ConfigError, match="invalid_depth"):
        from_dict(MappingConfig, {"invalid_depth": "fill"})
