# CoMatcher version 5, continued (candidate; not shipped): version 5's run ended at its 3000
# steps with the validation still rising over the last fifth (`groupmatch train --config
# configs/train_comatcher_v5.yaml --status`: steps 2400-3000 +1.34 across, noise 0.73, not
# flat; issue 28 asks for training until flat). Its cosine schedule had reached its floor
# (lr 1e-4 x min_lr_factor 0.1), so this run goes on from its step-3000 file at that rate,
# held (min_lr_factor 1.0; a short warm-up for the new Adam moments), on the same mix, labels
# and distillation, 1000 more steps, validated every 100 so that its last fifth has three
# validations. Its step 0 is version 5's step 3000 validated again.
# The file to evaluate is chosen over both runs, set before this one: the best real
# validation AUC@5 among version 5's validated steps and this run's.
#   groupmatch train --config configs/train_comatcher_v5_long.yaml              # CPU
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
  init: out/training/v5/run/comatcher_mv_step03000.pt   # version 5's last step
optim:
  lr: 1.0e-5                       # version 5's last rate (1e-4 x 0.1)
  gate_lr_scale: 10.0
  min_lr_factor: 1.0              # held
  weight_decay: 0.0
  grad_clip: 1.0
  steps: 1000
  warmup: 20
  alpha: 1.0
  deep_supervision: true
  batch_groups: 1
  distill_weight: 0.5
  distill_kinds: [real]            # the sparse labels; synthetic and homography ones are exact
train:
  out_dir: out/training/v5-long/run
  seed: 1                          # another order of the groups than version 5's
  num_threads: 2
  checkpoint_every: 20
  val_every: 100
  # per kind; the best file is chosen on every real validation group (kangaroo 58 + milk 86):
  # 24 of them (about 70 pairs) moved the AUC@5 by about 3 from one validation to the next
  val_groups: {real: null, synthetic: 24, homography: 24}
  score_kinds: [real]
  log_every: 10
  log: log.jsonl
  device: cpu
