model:
  encoder: light
  pretrained: null
  strides:
  - 16
  - 4
  - 1
  channels:
  - 128
  - 128
  - 32
  shared_weights: true
  points: lidar
  solver:
    iterations: 5
    robust: barron
    robust_scale: 0.1
    learn_damping: true
    fixed_lambda: 0.001
    early_stop: true
    stop_trans_m: 0.01
    stop_rot_rad: 0.00017
    min_points: 10
    max_step_m: 5.0
  mode: search
  search:
    window_m: 10.0
    window_yaw_deg: 30.0
    yaw_step_deg: 2.5
    upsample: 2
    n_points: 512
    top_k: 3
    refine_top_k: 1
    min_points: 10
    tau_init: 0.02
    peak_radius: 1
  search_level: 0
  search_weight: 1.0
  min_quality: 0.0
  quality_coef:
  - 0.0
  - 1.0
  - 0.0
  cov_coef:
  - 0.0
  - 0.0
  - 0.0
  pab: true
  pab_alpha: 10.0
  beta_low: 10.0
  beta_high: 50.0
  loss_clamp: 50.0
  contrast_weight: 0.5
  contrast_points: 256
  contrast_tau: 0.1
  contrast_min_sep_px: 1.0
  norm_stats: batch
data:
  dataset: kitti
  root: data/train_all
  train_split: train
  val_split: val
  layout: patches
  sample:
    image_size:
    - 416
    - 128
    n_points: 1000
    sat_size_px: 256
    min_depth_m: 0.5
    max_depth_m: 120.0
    crop_jitter_m: 10.0
    init:
      lateral_m: 10.0
      longitudinal_m: 10.0
      yaw_deg: 30.0
      seed: 0
      distribution: uniform
  options: {}
  train_options:
    vary_per_epoch: true
    augment:
      enabled: true
      sat_rotation_deg: 180.0
  val_crop_jitter_m: 0.0
  val_sample:
    n_points: 5000
    sat_size_px: 512
    image_size:
    - 624
    - 192
optim:
  lr: 1.0e-05
  betas:
  - 0.9
  - 0.999
  weight_decay: 0.0
  grad_clip: 10.0
  ema_decay: 0.998
batch_size: 3
epochs: 1000
max_steps: null
max_time_s: 1800.0
num_workers: 1
seed: 0
log_every: 10
val_every: 200
val_max_frames: 120
val_batch_size: 1
val_solver_iterations: 20
best_metric: worst_drive_position_m
checkpoint_every: 25
device: auto
find_unused_parameters: true
init_weights: sibcl_fg/assets/sibcl_default.pt
amp: 'off'
