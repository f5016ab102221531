"""Held-out evaluation on hand-made renders: pixel-weighted depth L1, the decode distance, labels
beyond the palette, and a subspace network's pixel subset (compositing, cube clipping and the
frame choice are tested in tests/app/test_app_cores.py)."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.eval.heldout import HeldoutFrame, cube_renderer, evaluate_heldout, owned_ray_span
from semslam.geometry import Intrinsics, make_T
from semslam.keyframes.cube import Cube
from semslam.render import RenderSettings
from semslam.semantics.palette import Palette

INTR = Intrinsics(fx=50.0, fy=50.0, cx=19.5, cy=14.5, width=40, height=30)


def _render(depth, rgb=0.5, sem=None, acc=1.0):
    h, w = INTR.height, INTR.width
    r = {"rgb": np.full((h, w, 3), rgb, np.float32), "depth": np.broadcast_to(np.float32(depth), (h, w)).copy(),
         "acc": np.full((h, w), acc, np.float32)}
    if sem is not None:
        r["semantic_rgb"] = np.broadcast_to(np.asarray(sem, np.float32), (h, w, 3)).copy()
    return r


def _frame(index, depth, semantic=None):
    h, w = INTR.height, INTR.width
    return HeldoutFrame(index=index, map_id=0, T_world_cam=np.eye(4), rgb=np.full((h, w, 3), 128, np.uint8),
                        depth=np.asarray(depth, np.float32), semantic=semantic)


def test_depth_l1_is_pixel_weighted_over_all_frames():
    h, w = INTR.height, INTR.width
    gt_a = np.full((h, w), 2.0, np.float32)  # every pixel valid, rendered 1 cm off
    gt_b = np.zeros((h, w), np.float32)
    gt_b[:3, :4] = 2.0  # 12 valid pixels, rendered 10 cm off
    renders = {0: _render(2.01), 1: _render(2.10)}
    seen = []
    block = evaluate_heldout([_frame(0, gt_a), _frame(1, gt_b)], lambda fr: [lambda T, intr: renders[fr.index]], INTR,
                             on_frame=lambda res: seen.append((res.frame.index, res.depth_error.pixels)))
    n_a, n_b = h * w, 12
    assert block["depth_l1_cm"] == pytest.approx((n_a * 1.0 + n_b * 10.0) / (n_a + n_b), rel=1e-4)
    assert block["depth_l1_cm"] != pytest.approx(5.5, rel=1e-2)  # not the mean of the frames' means
    assert block["frames"] == 2 and block["resolution"] == [w, h] and seen == [(0, n_a), (1, n_b)]
    assert block["semantic"] is None and block["psnr_db"] > 40.0


def test_frames_no_network_renders_are_skipped():
    gt = np.full((INTR.height, INTR.width), 2.0, np.float32)
    block = evaluate_heldout(
        [_frame(0, gt), _frame(1, gt)],
        lambda fr: [lambda T, intr: None] if fr.index == 0 else [lambda T, intr: _render(2.0)],
        INTR,
    )
    assert block["frames"] == 1 and block["depth_l1_cm"] == pytest.approx(0.0, abs=1e-4)


def test_labels_beyond_the_palette_are_unknown_and_the_decode_distance_is_honoured():
    palette = Palette.create(4)
    h, w = INTR.height, INTR.width
    gt = np.full((h, w), 2, np.int32)
    gt[:, : w // 2] = 99  # an id no network can have learnt
    c2 = palette.colours_float[2]
    off = np.clip(c2 + np.array([0.1, 0.1, 0.1], np.float32), 0, 1)  # ~0.17 from class 2 (if not clipped)
    dist = float(np.linalg.norm(off - c2))
    assert 0.05 < dist < 0.25
    frame = _frame(0, np.full((h, w), 2.0, np.float32), semantic=gt)
    fn = lambda fr: [lambda T, intr: _render(2.0, sem=off)]  # noqa: E731
    wide = evaluate_heldout([frame], fn, INTR, palette=palette, max_distance=0.25)
    # the block is there; the id-99 pixels count as unknown (not scored), the rest decode to class 2
    assert wide["semantic"] is not None and wide["semantic"]["miou"] == pytest.approx(100.0)
    tight = evaluate_heldout([frame], fn, INTR, palette=palette, max_distance=dist / 2)
    assert tight["semantic"]["miou"] == pytest.approx(0.0)  # too far from every colour: unknown, a miss


class _FakeMapper:
    """Records what it was asked to render; its surface is a plane at grid-frame z = 2."""

    class cfg:
        near = 0.05

    def __init__(self):
        self.calls = []
        self.spans = []
        self.settings = []

    def render_settings(self):
        return RenderSettings()

    def render(self, T, intr, *, semantics, normals, uint8, pixels, t_range=None, settings=None):
        self.calls.append((np.array(T), np.array(pixels)))
        self.spans.append(t_range)
        self.settings.append(settings)
        h, w = intr.height, intr.width
        depth = np.where(pixels, np.float32(2.0 - T[2, 3]), 0).astype(np.float32)
        return {"rgb": np.zeros((h, w, 3), np.float32), "depth": depth, "acc": pixels.astype(np.float32)}


def test_a_subspace_network_renders_only_the_pixels_crossing_its_cube():
    # the grid frame is the map frame turned 90 degrees about z and shifted
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_map_grid = make_T(Rz, np.array([3.0, 0.0, 0.0]))
    cube = Cube(key=(0, 0, 0), center=np.array([1.0, 0.0, 2.0]), size=2.0, margin=0.0, T_map_grid=T_map_grid)
    m = _FakeMapper()
    fn = cube_renderer(m, cube, semantics=False)
    # a camera at the grid origin looking down grid +z: the cube covers x in [0, 2], the right half
    T_map_cam = T_map_grid @ np.eye(4)
    r = fn(T_map_cam, INTR)
    T_used, mask = m.calls[-1]
    np.testing.assert_allclose(T_used, np.eye(4), atol=1e-12)  # rendered in the grid frame
    assert mask[:, INTR.width // 2 + 1:].all() and not mask[:, : INTR.width // 2].any()
    assert np.all(r["acc"][~mask] == 0) and np.all(r["acc"][mask] == 1)
    # looking away from the cube: nothing to render, no call
    away = T_map_grid @ make_T(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
    assert fn(away, INTR) is None and len(m.calls) == 1


def test_a_network_counts_only_the_surface_its_cube_owns():
    # two cubes side by side along grid x, overlapping by their 1 m margins; the camera sees the plane
    # z = 2 over x in [1.2, 2.8]: all of it inside the left cube grown, its x > 2 half in the right core
    left = Cube(key=(0, 0, 0), center=np.array([0.0, 0.0, 2.0]), size=4.0, margin=1.0)
    right = Cube(key=(1, 0, 0), center=np.array([4.0, 0.0, 2.0]), size=4.0, margin=1.0)
    m = _FakeMapper()
    cam = make_T(np.eye(3), np.array([2.0, 0.0, 0.0]))  # looking down +z
    alone = cube_renderer(m, left, semantics=False)(cam, INTR)["acc"] > 0
    mine = cube_renderer(m, left, semantics=False, cubes=[left, right])(cam, INTR)["acc"] > 0
    theirs = cube_renderer(m, right, semantics=False, cubes=[left, right])(cam, INTR)["acc"] > 0
    half = INTR.width // 2
    assert alone.all()  # without its neighbours a network answers for all of its grown cube
    assert mine[:, :half].all() and not mine[:, half:].any()  # the right cube owns x > 2
    assert theirs[:, half:].all() and not theirs[:, :half].any()


def test_each_network_marches_only_the_span_of_a_ray_its_cube_owns():
    # two 4 m cubes along grid z (margins 1 m), the camera in the near one looking down +z through
    # the face z = 2 between them: the near cube owns each ray up to that face, the far one after it
    near = Cube(key=(0, 0, 0), center=np.array([0.0, 0.0, 0.0]), size=4.0, margin=1.0)
    far = Cube(key=(0, 0, 1), center=np.array([0.0, 0.0, 4.0]), size=4.0, margin=1.0)
    cam = make_T(np.eye(3), np.array([0.0, 0.0, -1.0]))
    lo0, hi0, own0 = owned_ray_span(INTR, cam, [near, far], 0, pad=0.0)
    lo1, hi1, own1 = owned_ray_span(INTR, cam, [near, far], 1, pad=0.0)
    assert own0.all() and own1.all()
    # z-depth of the face z = 2 is 3 m from the camera at z = -1, for every pixel
    np.testing.assert_allclose(hi0, 3.0, atol=2e-3)
    np.testing.assert_allclose(lo1, 3.0, atol=2e-3)
    assert np.all(lo0 < 0.01)  # the near span starts at the camera, inside its cube
    # the far span ends where the ray leaves the far cube grown: its z = 7 back face at z-depth 8
    # for the central pixels, its side faces (|x| or |y| = 3) sooner for the outer ones
    c = (INTR.height // 2, INTR.width // 2)
    assert hi1[c] == pytest.approx(8.0, abs=2e-3) and np.all(hi1 <= 8.0 + 2e-3)
    # the pad widens both ends
    lo1p, hi1p, _ = owned_ray_span(INTR, cam, [near, far], 1, pad=0.02)
    np.testing.assert_allclose(lo1 - lo1p, 0.02, atol=1e-5)
    # the renderer hands the span and an every-pixel march to its network
    m = _FakeMapper()
    cube_renderer(m, far, semantics=False, cubes=[near, far])(cam, INTR)
    lo, hi = m.spans[-1]
    assert lo[c] == pytest.approx(3.0 - 0.02, abs=2e-3) and hi[c] == pytest.approx(8.02, abs=2e-3)
    assert m.settings[-1].guide_stride == 1 and m.settings[-1].n_coarse >= RenderSettings().n_coarse
    # a lone network (no neighbours) marches its whole box, as a viewer would
    cube_renderer(m, far, semantics=False)(cam, INTR)
    assert m.spans[-1] is None


def test_reference_depth_is_sampled_at_the_pixel_centres_the_render_uses():
    # a depth edge at full-resolution column 21: at 1/4 the render's pixel 5 samples column 21.5
    # (pixel-centre convention), so the reference must come from the block centre, not its corner
    full = Intrinsics(fx=200.0, fy=200.0, cx=79.5, cy=59.5, width=160, height=120)
    depth = np.full((120, 160), 1.0, np.float32)
    depth[:, 21:] = 2.0
    intr = full.scaled(0.25)
    u = np.arange(intr.width)
    u_full = (u + 0.5) * 4 - 0.5  # where each low-resolution pixel's ray goes through
    rendered = np.broadcast_to(np.where(u_full < 21, 1.0, 2.0).astype(np.float32), (intr.height, intr.width)).copy()
    fr = HeldoutFrame(index=0, map_id=0, T_world_cam=np.eye(4), rgb=np.zeros((120, 160, 3), np.uint8), depth=depth)
    block = evaluate_heldout(
        [fr],
        lambda f: [
            lambda T, i: {
                "rgb": np.zeros((i.height, i.width, 3), np.float32),
                "depth": rendered,
                "acc": np.ones_like(rendered),
            }
        ],
        full,
        0.25,
    )
    assert block["depth_l1_cm"] == pytest.approx(0.0, abs=1e-6)


def test_the_semantic_colour_is_the_surfaces_not_dimmed_by_opacity():
    palette = Palette.create(4)
    c = palette.colours_float[3]
    h, w = INTR.height, INTR.width
    frame = _frame(0, np.full((h, w), 2.0, np.float32), semantic=np.full((h, w), 3, np.int32))
    dim = _render(2.0, sem=0.6 * c, acc=0.6)  # a silhouette: 60 % opaque, its colour weighted as much
    block = evaluate_heldout([frame], lambda fr: [lambda T, intr: dim], INTR, palette=palette)
    assert block["semantic"]["miou"] == pytest.approx(100.0)
