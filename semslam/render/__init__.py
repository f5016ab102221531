"""Rays, sampling and NeuS volume rendering."""
