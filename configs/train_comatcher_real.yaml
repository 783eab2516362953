# CoMatcher version 3 (the shipped file since 2026-12-21): the version 2 file fine-tuned on
# groups of real photos (../shared/datasets/real, labelled from reference geometry:
# benchmarks/build_real_reference.py) mixed with the homography and 3D synthetic groups of
# version 2. Starts from version 2 (model.init) rather than zero gates: its blocks already help
# on the synthetic sets and cost what the speed criterion allows, and a fine-tune needs far
# fewer CPU steps than a new run. Version 2 is no longer the shipped file; put it in place with
#   mkdir -p out/training/v2 && git show dbf6c9c:groupmatch/weights/comatcher_disk.pt > out/training/v2/comatcher_disk_v2.pt
# Same blocks as version 2 (layers 1-2, local Source Cross), so the cost per layer is the same.
# The best file is chosen on the real validation scenes (kangaroo, milk), never trained on.
# Several sets are licensed for non-commercial use only (docs/MODEL_CARD.md names them).
# Resumable: rerun the same command (checkpoints every 20 steps).
#   groupmatch train --config configs/train_comatcher_real.yaml              # CPU
#   groupmatch train --config configs/train_comatcher_real.yaml --device cuda --batch-groups 8
# Relative paths are relative to the current directory (the project root).
data:
  root: out/training/v2            # the synthetic and homography caches of the v2 configs
  size: [640, 480]
  images_per_scene: 16
  presets: [occluded, repetitive]
  textures: ../shared/datasets/textures
  val_texture_split: 240
  train_scenes: 8
  train_seed: 2000
  val_scenes: 4
  val_seed: 920000
  num_sources: [2, 4]              # every source
  overlap: [0.1, 0.7]              # co-visibility of each source with the target
  overlap_kind: covisibility
  groups_per_target: 2
  features: {type: disk, max_keypoints: 1024, resize_max: null}
  max_keypoints: 512               # per image in training and validation (CPU time)
  tracks: lightglue
  mix: {real: 0.5, synthetic: 0.25, homography: 0.25}
  homography:
    size: [480, 320]
    views: 5
    train_photos: 100
    val_photos: 20
    seed: 5000
  real:
    datasets: ../shared/datasets/real
    cache: out/real                # features, reference.h5 and groups.pt per scene
    train_scenes: [bird-carving, blowtorch, can, ethiopian-head, figurine, fox, mold-gold-cape,
                   south-building, statue-of-liberty]
    val_scenes: [kangaroo, milk]
    features: {type: disk, max_keypoints: 2048, resize_max: null}  # the pipeline's DISK
    no_epipolar_scenes: [ethiopian-head]   # a turntable: the background moves with the object
    groups_per_target: 2
    max_groups: 120                # per scene: balances 29- and 184-photo scenes
    # reference reconstructions of the sets without gt/. COLMAP's SIFT points alone label few
    # DISK matches (6 a pair on statue-of-liberty, 44 on south-building), so DISK points
    # triangulated with the model's cameras held fixed are added, as the gt scenes have them
    colmap:
      south-building: {camera_mode: single, camera_model: SIMPLE_RADIAL,
                       camera_params: "852.817,512,384,-0.020211",   # its SOURCE.md's prior
                       triangulate: [disk]}
      statue-of-liberty: {camera_mode: per_image, camera_model: SIMPLE_RADIAL,
                          triangulate: [disk]}
model:
  multiview: true
  geometric: true
  correlation: true
  train_trunk: false
  train_confidence: true
  layers: [1, 2]                   # version 2's layers
  source_window: 1
  init: out/training/v2/comatcher_disk_v2.pt   # version 2 (the header says how to get it)
optim:
  lr: 1.0e-4                       # half of version 2's: a fine-tune
  gate_lr_scale: 10.0
  min_lr_factor: 0.1
  weight_decay: 0.0
  grad_clip: 1.0
  steps: 3000
  warmup: 50
  alpha: 1.0
  deep_supervision: true
  batch_groups: 1
train:
  out_dir: out/training/real/run
  seed: 0
  num_threads: 2
  checkpoint_every: 20
  val_every: 200
  # per kind; the best file is chosen on every real validation group (kangaroo 58 + milk 86):
  # 24 of them (about 70 pairs) moved the AUC@5 by about 3 from one validation to the next
  val_groups: {real: null, synthetic: 24, homography: 24}
  score_kinds: [real]
  log_every: 10
  log: log.jsonl
  device: cpu
