"""Keyframe optimisation of the neural field."""
