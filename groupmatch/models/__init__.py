"""Neural networks: DISK (features), LightGlue (pairwise) and CoMatcher (groupwise)."""
