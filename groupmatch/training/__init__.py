"""Training of CoMatcher's multi-view modules on synthetic groups."""
