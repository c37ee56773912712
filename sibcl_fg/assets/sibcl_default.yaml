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
    iterations: 10
    robust: barron
    robust_scale: 0.1
    learn_damping: true
    fixed_lambda: 0.001
    early_stop: true
    stop_trans_m: 0.01
    stop_rot_rad: 0.00017
    min_points: 10
    max_step_m: 5.0
  pab: true
  pab_alpha: 10.0
  beta_low: 10.0
  beta_high: 50.0
  loss_clamp: 50.0
data:
  dataset: kitti
  root: data/train_all
  train_split: train
  val_split: val
  layout: patches
  sample:
    image_size:
    - 624
    - 192
    n_points: 2000
    sat_size_px: 384
    min_depth_m: 0.5
    max_depth_m: 120.0
    init:
      lateral_m: 10.0
      longitudinal_m: 10.0
      yaw_deg: 30.0
      seed: 0
      distribution: uniform
  options: {}
  train_options:
    vary_per_epoch: true
optim:
  lr: 0.0002
  betas:
  - 0.9
  - 0.999
  weight_decay: 0.0
  grad_clip: 10.0
batch_size: 3
epochs: 50
max_steps: null
max_time_s: 5700.0
num_workers: 1
seed: 0
log_every: 10
val_every: 300
val_max_frames: 30
val_batch_size: 1
best_metric: position_median_m
checkpoint_every: 50
device: auto
find_unused_parameters: true
