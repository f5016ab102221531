"""Viewer core: entity paths, blueprint and logging helpers (the only place that imports rerun)."""
