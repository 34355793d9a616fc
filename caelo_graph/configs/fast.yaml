# Faster, less accurate: 256 interest points instead of 1024 (the speed/accuracy curve of
# `python scripts/speed_accuracy.py --kitti-root /tmp/kitti`). Measured on this project's 2 cores:
# 2.0x the default's frames/s (1.97-2.11x over three interleaved rounds); Table 3 gap 1 RTE 0.054 m
# (default 0.031), inliers 47.4 % (63.5 %); gap 5 RTE 0.115 m (0.059), success 96 % (100 %); pooled
# clean ATE 0.043 m (0.022). The milder point, 1.5x for +0.005 m RTE at gap 1 and +0.003 m ATE:
# --set detection.max_keypoints=512. Use: caelo-graph odom --config fast
detection:
  max_keypoints: 256
