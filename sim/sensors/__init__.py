"""Simulated exteroceptive sensors (cameras, RGB-D, 2D LiDAR, vertical LRF) for the sim backend."""
