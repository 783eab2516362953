# The hloc-style pairwise baseline: DISK + LightGlue on every retrieval pair.
features:
  type: disk
matcher:
  type: lightglue
