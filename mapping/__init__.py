"""Dempster-Shafer math, voxel maps and map metrics."""
