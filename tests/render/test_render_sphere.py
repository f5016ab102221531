"""An analytic sphere SDF, rendered from a pose without measured depth, gives the right depth and normals."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from semslam.geometry import Intrinsics, make_T
from semslam.render import RenderSettings, render_image, render_rays


class SphereField:
    """Stands in for SemanticSDFField: sphere of radius r at c; colour = normal-ish, semantic red."""

    def __init__(self, c=(0.2, -0.1, 3.0), r=0.8):
        self.c = torch.tensor(c)
        self.r = r
        self.bounds_min = torch.tensor([-3.0, -3.0, -1.0])
        self.bounds_max = torch.tensor([3.0, 3.0, 6.0])
        self.finest_cell_m = 0.005

    def sdf(self, p):
        return (p - self.c).norm(dim=-1) - self.r

    def sdf_and_feature(self, p):
        return self.sdf(p), p

    def color(self, geo):
        return ((geo - self.c) / self.r * 0.5 + 0.5).clamp(0, 1)

    def semantic(self, geo):
        return torch.tensor([1.0, 0.0, 0.0]).expand(geo.shape[0], 3)

    def sdf_gradient(self, p, eps):
        n = p - self.c
        return n / n.norm(dim=-1, keepdim=True)


def analytic_depth(intr, T, c, r):
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dw = d @ T[:3, :3].T
    oc = T[:3, 3] - c
    a = (dw * dw).sum(1)
    b = dw @ oc
    disc = b * b - a * (oc @ oc - r * r)
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    return t.reshape(intr.height, intr.width), dw.reshape(intr.height, intr.width, 3)


def test_sphere_depth_and_normals():
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    angle = 0.2
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    T = make_T(R, [0.3, 0.0, 0.1])
    field = SphereField()
    c = field.c.numpy().astype(np.float64)
    settings = RenderSettings(n_coarse=64, n_fine=48, band=0.05, near=0.05, chunk=1000)
    out = render_image(field, 400.0, intr, torch.from_numpy(T).float(), settings)
    assert out["rgb"].shape == (48, 64, 3) and out["depth"].shape == (48, 64) and out["normal"].shape == (48, 64, 3)
    depth_ref, dw = analytic_depth(intr, T, c, 0.8)
    hit = depth_ref > 0
    assert 0.2 < hit.mean() < 0.9
    got = out["depth"].numpy()
    # silhouette agrees away from the rim, depth within 3 mm inside it
    inner = hit & (np.abs(got - depth_ref) < 1.0)
    assert (got[~hit] == 0).mean() > 0.97
    assert inner.sum() > 0.95 * hit.sum()
    assert np.median(np.abs(got[inner] - depth_ref[inner])) < 0.003
    p = T[:3, 3] + depth_ref[..., None] * dw
    n_ref = (p - c) / 0.8
    cos = (out["normal"].numpy()[inner] * n_ref[inner]).sum(-1)
    assert np.median(cos) > 0.999
    sem = out["sem"].numpy()[inner]
    assert np.allclose(sem.mean(0), [1.0, 0.0, 0.0], atol=0.05)


def test_guided_march_matches_full_march():
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    field = SphereField(c=(0.1, 0.0, 2.5), r=0.9)
    T = torch.eye(4)
    full = render_image(field, 400.0, intr, T, RenderSettings(guide_stride=1), normals=False)
    guided = render_image(field, 400.0, intr, T, RenderSettings(guide_stride=4), normals=False)
    same = (full["depth"] > 0) == (guided["depth"] > 0)
    assert float(same.float().mean()) > 0.99
    both = (full["depth"] > 0) & (guided["depth"] > 0)
    assert float((full["depth"][both] - guided["depth"][both]).abs().max()) < 2e-3


def test_render_rays_on_known_samples():
    field = SphereField(c=(0.0, 0.0, 2.0), r=0.5)
    o = torch.zeros(1, 3)
    d = torch.tensor([[0.0, 0.0, 1.0]])
    t = torch.linspace(1.0, 2.0, 201)[None]
    r = render_rays(field, o, d, t, 2000.0)
    assert abs(float(r["depth"][0]) - 1.5) < 2e-3
    assert abs(float(r["acc"][0]) - 1.0) < 1e-3
    assert r["weights"].shape == (1, 200) and r["sem"].shape == (1, 3)


class BallBeforeWall(SphereField):
    """A ball (red labels) in front of the wall z = ``wall`` (blue labels): the SDF is the nearer of the two."""

    def __init__(self, c=(0.0, 0.0, 2.0), r=0.5, wall=3.0):
        super().__init__(c, r)
        self.wall = wall

    def sdf(self, p):
        return torch.minimum((p - self.c).norm(dim=-1) - self.r, self.wall - p[:, 2])

    def color(self, geo):
        on_ball = ((geo - self.c).norm(dim=-1) - self.r).abs() < (self.wall - geo[:, 2]).abs()
        return torch.where(on_ball[:, None], torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0]))

    semantic = color


def test_a_ray_that_grazes_a_silhouette_renders_what_lies_behind_it():
    field = BallBeforeWall()
    c = field.c.numpy().astype(np.float64)
    intr = Intrinsics(200.0, 200.0, 63.5, 47.5, 128, 96)
    v, u = np.mgrid[0:96, 0:128].astype(np.float64)
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    # how deep each pixel's ray dips into the ball: its closest approach to the centre, less the radius
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    gap = np.linalg.norm(np.cross(dn, c), axis=-1) - 0.5
    rim = (gap > -0.003) & (gap < 0.0)  # a chord of a few cm through the ball's rim
    assert rim.sum() > 30
    settings = RenderSettings(n_coarse=64, n_fine=16, band=0.04)
    old = render_image(field, 400.0, intr, torch.eye(4), dataclasses.replace(settings, past_grazes=0), normals=False)
    new = render_image(field, 400.0, intr, torch.eye(4), settings, normals=False)
    old_d, new_d = old["depth"].numpy(), new["depth"].numpy()
    # the march finds the rim, whose band holds too little weight: without marching on, a hole (depth 0)
    assert (old_d[rim] == 0).mean() > 0.4
    # marching on, every rim pixel is a surface: the wall behind (its depth and label) or the ball
    on_wall, on_ball = np.abs(new_d[rim] - 3.0) < 0.02, (new_d[rim] > 1.7) & (new_d[rim] < 2.0)  # the rim: z ~ 1.83
    assert (on_wall | on_ball).all() and on_wall.sum() > (old_d[rim] == 0).sum() // 2
    sem = new["sem"].numpy()[rim] / new["acc"].numpy()[rim, None]
    assert (sem[on_wall, 2] > 0.9).all() and (sem[on_ball, 0] > 0.9).all()
    # the ball and the bare wall are unchanged
    ball, wall = gap < -0.02, gap > 0.05
    assert np.abs(new_d[ball] - old_d[ball]).max() < 1e-4 and np.abs(new_d[wall] - old_d[wall]).max() < 1e-4
    assert np.abs(new_d[wall] - 3.0).max() < 0.01


def test_a_ray_span_that_starts_past_a_surface_renders_what_lies_behind_it():
    field = BallBeforeWall()
    intr = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    settings = RenderSettings(guide_stride=1)
    whole = render_image(field, 400.0, intr, torch.eye(4), settings, normals=False)["depth"].numpy()
    centre = whole[20:28, 28:36]
    assert np.allclose(centre, 1.5, atol=0.03)  # the ball's front, z = 2 - 0.5 at the centre
    n = intr.height * intr.width
    # every ray's span starts at z = 2.6: past the ball, in front of the wall z = 3
    span = (torch.full((n,), 2.6), torch.full((n,), 10.0))
    past = render_image(field, 400.0, intr, torch.eye(4), settings, normals=False, t_range=span)["depth"].numpy()
    assert np.allclose(past, 3.0, atol=0.01)
    # a span that ends before the ball: no surface anywhere
    short = render_image(field, 400.0, intr, torch.eye(4), settings, normals=False,
                         t_range=(torch.zeros(n), torch.full((n,), 1.0)))
    assert float(short["acc"].max()) < 0.5 and float(short["depth"].abs().max()) == 0.0
