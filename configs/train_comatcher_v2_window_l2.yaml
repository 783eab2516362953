# CoMatcher v2 with the local Source Cross (model.source_window: 1) and Source/Target Cross in
# layer 2 only: half the blocks of train_comatcher_v2_window.yaml (the shipped file), for the
# speed criterion at 1024 points and 4 sources, where that file costs 1.32-1.45x LightGlue
# adaptive (docs/MODEL_CARD.md#speed). With random gates, layer 2 alone cost 1.13-1.19x
# (benchmarks/bench_comatcher_speed.py --source-window 1 --gate-layers 2). Same data (data.root
# is shared) and schedule; its own run folder. Resumable: rerun the same command.
# Result (1500 steps, 60 min): its heads made passes deeper, so it cost more than the shipped
# file, and it was behind it on the tuning split: not shipped (docs/MODEL_CARD.md).
#   groupmatch train --config configs/train_comatcher_v2_window_l2.yaml       # CPU
#   groupmatch train --config configs/train_comatcher_v2_window_l2.yaml --device cuda
# Relative paths are relative to the current directory (the project root).
data:
  root: out/training/v2            # scenes, features and label caches (never committed)
  size: [640, 480]
  images_per_scene: 16             # cameras ~10 degrees apart on an arc
  presets: [occluded, repetitive]
  textures: ../shared/datasets/textures
  val_texture_split: 240           # bsds500 photos [0, 240) train; the rest + misc validation
  train_scenes: 8
  train_seed: 2000
  val_scenes: 4
  val_seed: 920000
  num_sources: [2, 4]
  overlap: [0.1, 0.7]              # co-visibility of each source with the target
  overlap_kind: covisibility       # D2-Net co-visibility from depth, the pipeline's scale
  groups_per_target: 2
  features: {type: disk, max_keypoints: 1024, resize_max: null}
  max_keypoints: 512                # per image in training and validation (best DISK scores; CPU time)
  tracks: lightglue
  mix: {synthetic: 0.5, homography: 0.5}
  homography:
    size: [480, 320]
    views: 5
    train_photos: 100
    val_photos: 20
    seed: 5000
model:
  multiview: true
  geometric: true
  correlation: true
  train_trunk: false
  train_confidence: true           # CoMatcher's own confidence heads
  layers: [2]                      # Source/Target Cross of layer 2 only
  source_window: 1                 # local Source Cross: attention over the track mates
optim:
  lr: 2.0e-4
  gate_lr_scale: 10.0
  min_lr_factor: 0.1
  weight_decay: 0.0
  grad_clip: 1.0
  steps: 1500
  warmup: 50
  alpha: 1.0
  deep_supervision: true
  batch_groups: 1                  # groups per step; --batch-groups 8 on a GPU
train:
  out_dir: out/training/v2/run_window_l2
  seed: 0
  num_threads: 2
  checkpoint_every: 20
  val_every: 100
  val_groups: 16                   # per kind
  log_every: 10
  log: log.jsonl
  device: cpu
