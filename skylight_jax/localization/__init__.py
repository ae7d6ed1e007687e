"""Pose estimation: scan-to-model registration and accuracy metrics."""
