"""Rays, sampling and NeuS volume rendering."""

from semslam.render.image import RenderSettings, find_surfaces, render_image
from semslam.render.neus import neus_alpha, render_rays, render_weights, transmittance
from semslam.render.rays import camera_directions, image_directions, rays_from_pose
from semslam.render.sampling import (
    band_samples,
    depth_guided_samples,
    first_zero_crossing,
    march,
    ray_box_exit,
    stratified,
    surface_guided_samples,
)

__all__ = [
    "RenderSettings", "find_surfaces", "render_image", "neus_alpha", "render_rays", "render_weights", "transmittance",
    "camera_directions", "image_directions", "rays_from_pose", "depth_guided_samples",
    "first_zero_crossing", "ray_box_exit", "stratified", "surface_guided_samples", "band_samples", "march",
]
