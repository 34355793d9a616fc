# caelo-graph defaults: mirrors caelo_graph/config.py field for field (tests/test_config.py checks it).
data:
  kitti_root: ''
  vertical_correction_deg: 0.22
projection:
  rows: 69
  cols: 1800
  fov_up_deg: 2.0
  fov_down_deg: -24.8
  beams: 64
  crop_rows: 64
  crop_cols: 1792
  max_range_m: 1000.0
detection:
  window_half: 1
  min_valid_neighbours: 5
  border: 8
  score_threshold: 0.2
  max_keypoints: 1024
  min_range_m: 10.0
  eip_half: 7
description:
  voxel_sizes_m:
  - 0.02
  - 0.16
  - 0.64
  patch_size: 16
  batch_size: 1024
  dtype: auto
  patch_layout: centred
  max_voxels: 0
matching:
  mutual: false
  inlier_threshold_m: 1.0
  min_iterations: 100
  max_iterations: 10000
  confidence: 0.999
  min_inliers: 8
  refine_scale_m: 0.15
  refine_iterations: 10
  seed: 0
  point_sigma_floor_m: 0.05
keyframes:
  max_gap: 20
  min_gap: 1
registration:
  enabled: true
  initial_threshold_m: 1.0
  decay: 0.9
  min_threshold_m: 0.1
  max_iterations: 50
  use_ground_planes: true
  ground_voxel_m: 0.5
  max_correction_deg: 10.0
  max_correction_m: 5.0
  metric: plane
  min_correspondences: 30
  ground_z_max_m: -1.2
  point_sigma_floor_m: 0.02
backend:
  kind: backward
  backward_form: paper
  graph_solver: batch
  robust_kernel: none
  robust_k: 1.345
  relinearize_threshold: 0.01
  prediction_sigma_rot_rad: 0.05
  prediction_sigma_trans_m: 1.0
model:
  cae2d: cae2d.pt
  cae3d: cae3d.pt
  device: cpu
  frame_workers: 0
  threads: 0
synthetic:
  frames: 100
  seed: 0
  range_noise_m: 0.01
