"""Training of CoMatcher's multi-view modules.

Imports go one way: :mod:`.records` (the group record) <- the sources :mod:`.synthetic`,
:mod:`.homography`, :mod:`.real` <- :mod:`.batching` (caches and batches) <- :mod:`.metrics`
<- :mod:`.train`; :mod:`.config` (the settings and their defaults, read by all of them)
stands alone; :mod:`.curves` (the log and its curves) reads only :mod:`.config` and imports
no torch, so ``groupmatch train --status`` answers at once.
"""
