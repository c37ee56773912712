# The training campaign of the bundled model (scripts/campaign.sh): the light CPU encoder,
# trained as it is used: the exhaustive search on the coarse level (its NLL trains that level
# without unrolling an LM), the LM on the two finer levels from the search's best pose, the
# satellite crop centred on a point drawn +-10 m around the GPS position (the crop centre
# carries no information) and the satellite turned by up to +-180 deg. Validation keeps the
# paper's protocol (crop at the GPS point, +-10 m / +-30 deg prior) on the validation towns
# 201-203, never on the held-out towns 401-409.
# Units: image_size px (w, h), sat_size_px px, depths / jitter / window m, angles deg.
model:
  encoder: light
  strides: [16, 4, 1]       # px, levels coarse to fine
  channels: [128, 128, 32]
  shared_weights: true
  points: lidar
  mode: search              # search on level 0, then LM on levels 1-2
  search:
    window_m: 10.0          # m, the prior box half side
    window_yaw_deg: 30.0    # deg
    yaw_step_deg: 2.5       # deg
    upsample: 2             # lattice step = 16 px * gamma / 2 = 1.57 m
    n_points: 512           # points scored (the default)
    top_k: 3
    refine_top_k: 1
  search_weight: 1.0
  solver:
    iterations: 5           # per level in training (20 at test time)
    robust: barron
    robust_scale: 0.1
    learn_damping: true
    early_stop: true        # test time only
  pab: true
  pab_alpha: 10.0
  beta_low: 10.0
  beta_high: 50.0
  loss_clamp: 50.0
data:
  dataset: kitti
  root: data/train_all      # scripts/campaign.sh merges data/train/* (+ data/val/* for val)
  train_split: train
  val_split: val
  layout: patches
  sample:
    # the cheap size of training: 4x the samples per CPU-hour of 624 x 192 / 384 px / 2000
    # points (scripts/bench_train.py); the network is fully convolutional, and evaluation
    # runs at the paper's 512 px crop and 5000 points
    image_size: [416, 128]  # px
    n_points: 1000
    sat_size_px: 256        # px (~50 m)
    min_depth_m: 0.5        # m
    max_depth_m: 120.0      # m
    crop_jitter_m: 10.0     # m, training split only; validation: val_crop_jitter_m
    init:
      lateral_m: 10.0       # m
      longitudinal_m: 10.0  # m
      yaw_deg: 30.0         # deg
      seed: 0
  val_crop_jitter_m: 0.0    # m: the paper's protocol
  # validation at the paper's evaluation sizes (README's Table I protocol), so that best.pt is
  # chosen by the score it is evaluated with: at the training sizes (256 px, 1000 points) the
  # step-1900 model scored 1.22 m against the bundled model's 1.43 m, yet was worse than it on
  # suburb and rural at 512 px / 5000 points
  val_sample:
    n_points: 5000
    sat_size_px: 512        # px
    image_size: [624, 192]  # px, the size evaluate (final_eval.sh) and smooth run at
  train_options:
    vary_per_epoch: true
    augment:
      enabled: true
      sat_rotation_deg: 180.0  # deg
optim:
  lr: 1.0e-4
  weight_decay: 0.0
  grad_clip: 10.0
batch_size: 3
epochs: 1000
max_steps: null
max_time_s: 1800.0          # s per stretch; scripts/campaign.sh resumes
num_workers: 1
seed: 0
log_every: 10
val_every: 200              # steps (a validation at 512 px / 5000 points: ~15 min niced)
val_max_frames: 120
val_batch_size: 1
val_solver_iterations: 20   # LM iterations a level in validation: the bundle's test-time 20
# best.pt: the worst validation drive's median (twelfth session; until step 20175 the pooled
# median, which kept falling while the rural drive's rose from 0.31 m at step 8800 to 0.52 m)
best_metric: worst_drive_position_m
checkpoint_every: 25        # steps
device: auto
init_weights: sibcl_fg/assets/sibcl_default.pt  # a new campaign fine-tunes the bundled model
