# CoMatcher version 4 (candidate; not shipped): version 3 fine-tuned further on the same mix,
# with two kinds of labels version 3 never saw (docs/benchmarks.md, statue-of-liberty: the
# default's passes of 3-4 sources give false pairs between opposite views of a statue about
# twice LightGlue's inliers):
# - the occlusion rule (data.real.occlusion_ratio): a keypoint whose point lies behind the
#   surface the other view sees there is unmatched (on the synthetic label scene 1518 more
#   unmatched, 7 of them visible by depth: tests/test_reference.py);
# - look-alike groups (data.real.lookalikes): pairs that the pipeline's overlap stage matches
#   but that see none of each other (reference co-visibility at most 0.02; on
#   statue-of-liberty 621 of its 1925 pairs, 313 of them more than 90 degrees apart), with the
#   look-alike's co-visible views as further sources, as a group meets a target at inference.
# Starts from version 3 (its blocks already help on real photos; a fine-tune needs far fewer
# CPU steps). Put version 3 in place first (it is the shipped file at 51f61fd):
#   mkdir -p out/training/v3 && git show 51f61fd:groupmatch/weights/comatcher_disk.pt > out/training/v3/comatcher_disk_v3.pt
# and version 2's caches of synthetic and homography groups (configs/train_comatcher_real.yaml's
# header). The real label caches are labelled again (their settings differ from version 3's).
# The best file is chosen on the real validation scenes (kangaroo, milk), never trained on.
# Several sets are licensed for non-commercial use only (docs/MODEL_CARD.md names them).
# Resumable: rerun the same command (checkpoints every 20 steps). From a bare checkout,
# `benchmarks/run_candidate.sh configs/train_comatcher_v4.yaml v4` does all of it: version 3 in place, the training, the evaluation.
#   groupmatch train --config configs/train_comatcher_v4.yaml              # CPU
#   groupmatch train --config configs/train_comatcher_v4.yaml --device cuda --batch-groups 8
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
    occlusion_ratio: 1.25          # behind points 1.25x nearer: on the synthetic label scene
                                   # 1518 more unmatched, 0.5% visible by depth (1.1: 1679,
                                   # 0.7%; 1.5: 874, 0.8%)
    lookalikes: 40                 # look-alike groups per scene beyond max_groups
    # and their unlabelled points unmatched in training: a look-alike source's labels reach
    # 1-5% of its keypoints in most scenes (kangaroo, milk, bird-carving: median 105, 29, 26 of
    # 2048), and of the 230137 they label in the eleven caches 184 are matches (0.08%)
    lookalike_negatives: true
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
train:
  out_dir: out/training/v4/run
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
