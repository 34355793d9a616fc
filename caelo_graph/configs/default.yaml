# caelo-graph defaults: what `caelo-graph dump-config` prints; do not edit (a test checks it).
# Regenerate: python -m caelo_graph.commands.dump_config > caelo_graph/configs/default.yaml
data:
  kitti_root: ''
  vertical_correction_deg: 0.22
  deskew: auto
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
  batch_size: 256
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
  max_step_change_m: 0.3
  max_step_change_deg: 2.0
  step_change_period_s: 0.1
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
  loop_kernel: dcs
  loop_kernel_k: 30.0
model:
  cae2d: cae2d.pt
  cae3d: cae3d_distilled.pt
  device: cpu
  frame_workers: 0
  threads: 0
synthetic:
  frames: 100
  seed: 0
  range_noise_m: 0.01
  route: open
  start_m: 0.0
  direction: forward
  drive_seed: -1
  sweep_s: 0.0
  speed_mps: 0.0
loops:
  enabled: false
  context_source: eips
  rings: 20
  sectors: 60
  max_range_m: 80.0
  sensor_height_m: 1.73
  skip_recent_s: 30.0
  prior_radius_m: 15.0
  prior_drift: 0.1
  retrieval_candidates: 10
  verify_candidates: 2
  max_context_distance: 0.55
  redescribe_above_deg: 30.0
  second_yaw: true
  min_inliers: 30
  min_overlap: 0.35
  max_rms_m: 0.3
  overlap_gate_m: 0.5
  max_distance_m: 4.5
  sigma_floor_rot_rad: 0.001
  sigma_floor_trans_m: 0.01
  reanchor: true
  reanchor_neighbours: 1
  track: true
  satellites: 1
  database_keypoints: 448
  database_voxel_m: 0.5
  database_budget_bytes: 100000
train:
  epochs: 10
  lr: 0.001
  lr_schedule: constant
  seed: 0
  device: cpu
  max_steps: 0
  cae2d:
    batch_size: 4
    checkpoint_every: 10
    masked: true
  cae3d:
    batch_size: 256
    checkpoint_every: 50
    patches_per_scan: 64
    pos_weight: auto
  distil3d:
    batch_size: 512
    checkpoint_every: 200
    patches_per_scan: 1024
    hidden: 256
    augment: 1
