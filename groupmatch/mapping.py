"""The mapping stage: COLMAP's incremental mapper on the database, every model written.

Models go to ``sparse/0``, ``sparse/1``, ... by decreasing number of registered images.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap

pycolmap.logging.minloglevel = 2


def mapper_options(
    num_images: int, seed: int = 0, fix_intrinsics: bool = False, num_threads: int = 1
) -> pycolmap.IncrementalPipelineOptions:
    """Seeded options; small collections may form models of fewer than COLMAP's 10 images.

    One thread by default: COLMAP's mapper gives slightly different models from run to run with
    several (the same database, 366 or 367 points); ``num_threads=-1`` uses every core.
    """
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.num_threads = num_threads
    opts.min_model_size = max(2, min(10, num_images // 2))
    if num_images <= 2:
        # every track of two images is a two-view track, which COLMAP ignores by default
        opts.triangulation.ignore_two_view_tracks = False
    if fix_intrinsics:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    return opts


def global_options(
    num_images: int, seed: int = 0, num_threads: int = 1
) -> pycolmap.GlobalPipelineOptions:
    opts = pycolmap.GlobalPipelineOptions()
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.num_threads = num_threads
    opts.mapper.num_threads = num_threads
    opts.min_model_size = max(2, min(3, num_images))
    return opts


MAPPERS = ("incremental", "global")


def reconstruct(
    database_path: Path,
    image_dir: Path,
    sparse_dir: Path,
    num_images: int,
    seed: int = 0,
    fix_intrinsics: bool = False,
    mapper: str = "incremental",
    num_threads: int = 1,
) -> list[pycolmap.Reconstruction]:
    """Run the mapper and write the models, largest first, to ``sparse_dir/<k>`` (binary).

    ``incremental`` is COLMAP's mapper; ``global`` is GLOMAP's (pycolmap.global_mapping), faster
    on large collections. A known camera stays fixed in the incremental mapper. ``num_threads``
    1 makes runs reproducible (see :func:`mapper_options`), -1 uses every core.
    """
    tmp = sparse_dir.with_name(sparse_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if mapper == "global":
        opts = global_options(num_images, seed, num_threads)
        models = pycolmap.global_mapping(database_path, image_dir, tmp / "raw", opts)
    else:
        opts = mapper_options(num_images, seed, fix_intrinsics, num_threads)
        models = pycolmap.incremental_mapping(database_path, image_dir, tmp / "raw", opts)
    ranked = sorted(models.values(), key=lambda r: (-r.num_reg_images(), -r.num_points3D()))
    for k, rec in enumerate(ranked):
        (tmp / str(k)).mkdir()
        rec.write_binary(str(tmp / str(k)))
    shutil.rmtree(tmp / "raw", ignore_errors=True)
    shutil.rmtree(sparse_dir, ignore_errors=True)
    os.replace(tmp, sparse_dir)
    return ranked


def model_stats(rec: pycolmap.Reconstruction | None, total: int) -> dict:
    """The summary numbers of one model (zeros when there is none)."""
    if rec is None:
        return {
            "registered": 0,
            "total": total,
            "num_points3D": 0,
            "mean_track_length": 0.0,
            "mean_reproj_error": float("nan"),
        }
    return {
        "registered": rec.num_reg_images(),
        "total": total,
        "num_points3D": rec.num_points3D(),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reproj_error": float(rec.compute_mean_reprojection_error())
        if rec.num_points3D()
        else float("nan"),
    }


def registered_names(rec: pycolmap.Reconstruction) -> list[str]:
    return sorted(rec.images[i].name for i in rec.reg_image_ids())


def finite_or_none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)
