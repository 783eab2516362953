# Training CoMatcher's multi-view modules (Source Cross, Target Cross) on synthetic groups.
# Relative paths are relative to the current directory.
data:
  root: out/training/data          # scenes, DISK features and label caches (never committed)
  size: [320, 240]                 # rendered image size (width, height)
  images_per_scene: 16             # cameras ~10 degrees apart on an arc
  presets: [occluded, repetitive]
  textures: ../shared/datasets/textures  # relative to where groupmatch train runs (the project root)
  val_texture_split: 240           # bsds500 photos [0, 240) train; the rest + misc validation
  train_scenes: 4
  train_seed: 1000
  val_scenes: 6
  val_seed: 900000
  num_sources: [3, 4]              # M, drawn per group
  overlap: [0.15, 0.65]            # min(O[t, s], O[s, t]) of each source with the target
  groups_per_target: 1
  features: {type: disk, max_keypoints: 512, resize_max: null}
  max_keypoints: 256               # per image in training and validation (best DISK scores)
  tracks: true_matches             # intra-group tracks from true matches among the sources
model:
  multiview: true
  geometric: true
  correlation: true
  theta: lightglue                 # the shipped weights were trained with this schedule
  train_trunk: false               # LightGlue trunk frozen (its match heads included)
  train_confidence: false          # LightGlue's token-confidence heads (not in the shipped file)
optim:
  lr: 3.0e-4
  gate_lr_scale: 10.0               # zero-initialised residual gates learn 10x faster
  min_lr_factor: 0.1
  weight_decay: 0.0
  grad_clip: 1.0
  steps: 200
  warmup: 10
  alpha: 1.0                       # weight of the confidence BCE
  deep_supervision: true           # assignment NLL at every layer through the shared heads
train:
  out_dir: out/training/run
  seed: 0
  num_threads: 1
  checkpoint_every: 25
  val_every: 100
  val_groups: 12                   # validation groups used during training
  log_every: 5
  log: log.jsonl
