"""Viewer core: entity paths, blueprint and logging helpers (the only place that imports rerun).

Import ``semslam.viz.viewer`` (``Viewer``) only in the viewer process: this package's
``__init__`` and ``config`` / ``paths`` stay free of rerun so that every process can load the
config schema without importing rerun-sdk.
"""
