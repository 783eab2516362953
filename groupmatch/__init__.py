"""groupmatch: groupwise multi-view feature matching (CoMatcher) to COLMAP reconstructions."""

__version__ = "0.1.0"
