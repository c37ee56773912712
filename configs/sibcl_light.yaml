# SIBCL with the light CPU encoder, trained from scratch on a synthetic world
# (`sibcl-fg synth --out outputs/synth`). Every key is a field of sibcl_fg.train.TrainConfig;
# override any of them on the command line: `sibcl-fg train --config configs/sibcl_light.yaml
# --out outputs/train_light data.root=outputs/synth max_steps=2000`.
# Units: image_size px (w, h), sat_size_px px, depths m, init box m / deg, lr 1/step-ish (Adam).
model:
  encoder: light            # light | vgg16 | vgg19
  pretrained: null          # a local torchvision VGG state dict (VGG encoders only)
  strides: [16, 4, 1]       # px, output levels coarse to fine
  channels: [128, 128, 32]
  shared_weights: true      # one GaFE for both views (paper)
  points: lidar             # lidar | flat_ground (ablation)
  solver:
    iterations: 20          # per level (paper: 20)
    robust: barron
    robust_scale: 0.1
    learn_damping: true
    early_stop: true        # at test time only
  pab: true                 # pose-aware branch loss (paper)
  pab_alpha: 10.0
  beta_low: 10.0
  beta_high: 50.0
  loss_clamp: 50.0
data:
  dataset: kitti            # KITTI-CVL layout (the synthetic world writes it)
  root: outputs/synth
  train_split: train
  val_split: val
  layout: patches           # patches | grid | tiles
  sample:
    image_size: [624, 192]  # px (w, h): KITTI's 1242 x 375 halved, a multiple of 16
    n_points: 5000          # LiDAR points a frame (paper: 5000; data.sample.n_points=2000 trains faster)
    sat_size_px: 512        # px, satellite crop side (~100 m at 0.196 m/px)
    min_depth_m: 0.5
    max_depth_m: 120.0
    init:                   # training priors: uniform box around the truth (paper)
      lateral_m: 10.0
      longitudinal_m: 10.0
      yaw_deg: 30.0
      seed: 0
  options: {}               # more KITTI-CVL keys for all splits
  train_options:            # training split only
    vary_per_epoch: true    # redraw priors and points every epoch
optim:
  lr: 1.0e-4                # from scratch (paper: 1e-5 with an ImageNet VGG)
  weight_decay: 0.0
  grad_clip: 10.0           # max global gradient norm
batch_size: 3               # paper: 3 (per process under torchrun)
epochs: 50
max_steps: null
max_time_s: null            # s, stop cleanly before a session ends; continue with --resume
num_workers: 2
seed: 0
log_every: 10
val_every: 500              # steps
val_max_frames: 100
val_batch_size: 1
best_metric: position_median_m
checkpoint_every: 100       # steps
device: auto
