"""Metrics: images, depth, semantics, meshes, trajectories."""
