"""Voxel models: the grid, ground truth, THE traversal and its reductions, export."""
