# The defaults of `groupmatch reconstruct`, spelled out: DISK features, retrieval pairs, groups
# of up to 4 images, CoMatcher for the pairs between groups.
features:
  type: disk
  max_keypoints: null  # the extractor's default: DISK 2048, SIFT 8192
  resize_max: 1600
pairs:
  mode: retrieval
  min_overlap: 0.1
  top_k: 20
grouping:
  theta_min: 0.3
  theta_max: 0.7
  max_size: 4
  score_norm: group
  require_covisible: true  # every two members of a group share an overlap edge
matcher:
  type: comatcher
  filter_threshold: 0.1
  weights: null  # CoMatcher: the trained file that ships (docs/MODEL_CARD.md); untrained: zero gates
  pass_min_overlap: 0.1  # pairs the overlap estimate puts lower are matched by LightGlue alone
  pass_max_overlap: 0.4  # ... and those it puts higher: passes take the hard pairs between
connecting:
  min_track_score: 0.5  # verified matches scoring less do not join intra-group tracks
verification:
  max_error: 4.0
mapping:
  mapper: incremental
  num_threads: 1  # 1: reproducible models; -1: every core (faster, varies slightly)
executor:
  type: local  # local | ray (features, overlap and matching as Ray tasks)
  address: null  # a running Ray cluster; null starts a local instance
  num_cpus: null
seed: 0
device: auto
