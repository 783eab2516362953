# CoMatcher v2 with a local Source Cross (model.source_window: 1: each tracked point attends to
# its track mates only, linear in the points instead of quadratic) and Source/Target Cross in
# layers 1-2 only, which every pass runs: 1.21-1.27x LightGlue adaptive with random gates
# (benchmarks/bench_comatcher_speed.py --source-window 1 --gate-layers 1-2; docs/models.md).
# The data of train_comatcher_v2.yaml (data.root is shared): homography groups of real photos
# mixed with 3D synthetic groups at 640x480 whose intra-group tracks are built as inference
# builds them; CoMatcher's own confidence heads trained by the BCE. Its own run folder, and a
# schedule of 1500 steps (about 70 min on 2 CPU cores). Resumable: rerun the same command.
#   groupmatch train --config configs/train_comatcher_v2_window.yaml       # CPU
#   groupmatch train --config configs/train_comatcher_v2_window.yaml --device cuda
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
  layers: [1, 2]                   # Source/Target Cross of layers 1 and 2 only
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
  out_dir: out/training/v2/run_window
  seed: 0
  num_threads: 2
  checkpoint_every: 20
  val_every: 100
  val_groups: 16                   # per kind
  log_every: 10
  log: log.jsonl
  device: cpu
