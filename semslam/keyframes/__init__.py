"""Keyframe manager core: keyframe set, subspaces, Atlas."""
