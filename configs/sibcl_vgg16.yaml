# SIBCL as the public code trains it on KITTI-CVL: VGG16 GaFE (torchvision layout; pass a local
# ImageNet state dict with model.pretrained=PATH, none can be downloaded here), full-size
# inputs, 1280 px satellite patches, priors +-5 m / +-15 deg, 15 LM iterations a level in
# training (evaluate with model.solver.iterations=20), Adam 1e-5, batch 3. GPU-sized.
model:
  encoder: vgg16
  pretrained: null
  strides: [16, 4, 1]
  channels: [128, 128, 32]
  shared_weights: true
  points: lidar
  solver:
    iterations: 15          # public code: 15 in training, 20 at test time
    robust: barron
    robust_scale: 0.1
    learn_damping: true
    early_stop: true
  pab: true
  pab_alpha: 10.0
  beta_low: 10.0
  beta_high: 50.0
  loss_clamp: 50.0
data:
  dataset: kitti
  root: data/KITTI
  train_split: train
  val_split: test1
  layout: patches           # HighlyAccurate's satmap/<date>/<drive>/<frame>.png
  sample:
    image_size: null        # native KITTI 1242 x 375 px
    n_points: 5000
    sat_size_px: 1280       # px, the full patch (~250 m)
    min_depth_m: 0.5
    max_depth_m: 120.0
    init:
      lateral_m: 5.0        # m (public code's training box)
      longitudinal_m: 5.0
      yaw_deg: 15.0         # deg
      seed: 0
  options: {}
  train_options:
    vary_per_epoch: true
optim:
  lr: 1.0e-5                # paper
  weight_decay: 0.0
  grad_clip: 0.0
batch_size: 3
epochs: 20
max_steps: null
max_time_s: null
num_workers: 4
seed: 0
log_every: 20
val_every: 2000
val_max_frames: 500
val_batch_size: 1
best_metric: position_median_m
checkpoint_every: 500
device: auto
