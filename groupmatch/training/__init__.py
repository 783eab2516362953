"""Training of CoMatcher's multi-view modules.

Imports go one way: :mod:`.records` (the group record) <- the sources :mod:`.synthetic`,
:mod:`.homography`, :mod:`.real` <- :mod:`.batching` (caches and batches) <- :mod:`.metrics`
<- :mod:`.train`; :mod:`.config` stands alone.
"""
