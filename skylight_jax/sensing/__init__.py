"""Sensors: lidar and camera specs, poses, noise, ray bundles, images -> scans."""
