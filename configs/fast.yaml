# Faster, slightly less accurate: 512 interest points instead of 1024 (issue 11's speed/accuracy curve,
# `python scripts/speed_accuracy.py --kitti-root /tmp/kitti`). Measured on this project's 2 cores:
# 1.6x the default's frames/s; Table 3 gap 1 RTE 0.036 m (default 0.031), inliers 56.2 % (63.5 %);
# gap 5 RTE 0.077 m (0.059); pooled clean ATE 0.025 m (0.022). Use: caelo-graph odom --config configs/fast.yaml
detection:
  max_keypoints: 512
