"""Synthetic world: road layouts, traffic and clutter, LiDAR ray casting, sensor domains."""
