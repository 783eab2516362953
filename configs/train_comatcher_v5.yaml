# CoMatcher version 5 (candidate; not shipped): version 3 fine-tuned further on version 3's
# mix and labels, with a distillation term (optim.distill_weight): on the keypoints the sparse
# reference labels ignore, pairwise LightGlue's own matches and unmatched points are labels
# (training.losses.distillation_labels; the teacher is the frozen LightGlue trunk with zero
# gates). Why: version 3's passes match 1-4% fewer than LightGlue on pairs that need no help
# (Herz-Jesus-P8's 8 pass pairs: 3545 against 3624, the whole 0.23 AUC@5 it is behind;
# kangaroo-all's easy pairs 4-13% fewer, docs/pipeline.md), while on the labelled keypoints of
# the validation groups its recall is above LightGlue's (97.3% against 94.0%): it thins where the
# loss says nothing. Target Cross, which does the thinning at inference, is kept: turning it off
# loses on every tuning set (docs/pipeline.md). Weight 0.5: set before the run, not tuned (the
# labelled NLL stays the larger share on real groups, where most keypoints are unlabelled).
# No look-alike groups or occlusion rule (version 4's): those cost the co-visible pairs 2-5
# AUC@5 in version 4's lost runs (docs/models.md).
# Starts from version 3 (the shipped file at 51f61fd):
#   mkdir -p out/training/v3 && git show 51f61fd:groupmatch/weights/comatcher_disk.pt > out/training/v3/comatcher_disk_v3.pt
# and builds version 2's synthetic and homography caches and version 3's real label caches where
# they are missing. The best file is chosen on the real validation scenes (kangaroo, milk),
# never trained on. Several sets are licensed for non-commercial use only (docs/MODEL_CARD.md
# names them). Resumable: rerun the same command (checkpoints every 20 steps). From a bare
# checkout, `benchmarks/run_candidate.sh configs/train_comatcher_v5.yaml v5` does all of it:
# version 3 in place, the training, the evaluation.
#   groupmatch train --config configs/train_comatcher_v5.yaml              # CPU
#   groupmatch train --config configs/train_comatcher_v5.yaml --device cuda --batch-groups 8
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
  init: out/training/v3/comatcher_disk_v3.pt   # version 3 (the header says how to get it)
optim:
  lr: 1.0e-4                       # version 3's
  gate_lr_scale: 10.0
  min_lr_factor: 0.1
  weight_decay: 0.0
  grad_clip: 1.0
  steps: 3000
  warmup: 50
  alpha: 1.0
  deep_supervision: true
  batch_groups: 1
  distill_weight: 0.5
  distill_kinds: [real]            # the sparse labels; synthetic and homography ones are exact
train:
  out_dir: out/training/v5/run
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
