"""Poses, spherical projection and KNN back-projection: pure functions over arrays."""
