"""groupmatch: groupwise multi-view feature matching (CoMatcher) to COLMAP reconstructions.

The Python API mirrors the command line; each stage is a function that takes and returns paths::

    import groupmatch
    config = groupmatch.load_config("configs/fast.yaml", {"seed": 1})
    summary = groupmatch.reconstruct("images/", "out/", config)
    metrics = groupmatch.evaluate("out/sparse/0", "gt/")

Stages, in order: :func:`extract_features`, :func:`estimate_overlap`, :func:`group`,
:func:`connect`, :func:`match_groupwise` (or :func:`match_pairs` for the pairwise matchers),
:func:`build_database`, :func:`map_models`; plus :func:`synthesize` and :func:`export`.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> (module, attribute); imported on first use so `import groupmatch` stays light
_API = {
    "Config": ("config", "Config"),
    "load_config": ("config", "load_config"),
    "reconstruct": ("pipeline", "reconstruct"),
    "extract_features": ("features", "extract"),
    "estimate_overlap": ("retrieval", "run"),
    "group": ("grouping", "run"),
    "connect": ("connecting", "run"),
    "match_groupwise": ("groupwise", "run"),
    "match_pairs": ("matching", "match_pairs"),
    "build_database": ("colmap_db", "build_database"),
    "map_models": ("mapping", "reconstruct"),
    "evaluate": ("evaluate", "evaluate"),
    "synthesize": ("synthetic", "synthesize"),
    "export": ("export", "export"),
    "GroupmatchError": ("errors", "GroupmatchError"),
}

__all__ = sorted(_API)


def __getattr__(name: str):
    if name in _API:
        module, attr = _API[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module 'groupmatch' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
