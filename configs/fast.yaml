# Quick look: SIFT with mutual nearest neighbours and Lowe's ratio test, smaller images.
features:
  type: sift
  max_keypoints: 4096
  resize_max: 1024
matcher:
  type: nn
  ratio_test: 0.8
