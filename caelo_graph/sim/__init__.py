"""The simulated spinning LiDAR and its procedural drives, with exact ground truth."""
