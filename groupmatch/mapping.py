"""The mapping stage: COLMAP's incremental mapper on the database, every model written.

Models go to ``sparse/0``, ``sparse/1``, ... by decreasing number of registered images; no two
incremental models hold the same image.
"""

from __future__ import annotations

import itertools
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


def separate_models(names: list[str], map_images, min_size: int) -> list:
    """Models one at a time, each mapped from the images that no earlier model registered.

    ``map_images(names)`` maps those images alone and returns ``(model, registered names)``, or
    None when it finds no model. COLMAP's own loop starts each further model from any pair not
    yet tried and lets it share up to ``max_model_overlap`` (20) images with the others: on 135
    internet photos it built 49 more models of 10-23 images after the first, most of them of
    its images again (14 new images in all), in 26 of the stage's 69 minutes. Here the first
    model is the same, and the later ones hold only images that no other model holds.
    """
    remaining, models = list(names), []
    while len(remaining) >= max(2, min_size):
        found = map_images(remaining)
        if found is None or not found[1]:
            break
        model, registered = found
        # COLMAP keeps the first model of each run whatever its size; a later one of fewer than
        # min_size images is dropped here, as COLMAP's own loop drops it, and its images with it
        if not models or len(registered) >= min_size:
            models.append(model)
        remaining = [name for name in remaining if name not in registered]
    return models


def incremental_models(
    database_path: Path, image_dir: Path, out: Path, opts: pycolmap.IncrementalPipelineOptions
) -> list[pycolmap.Reconstruction]:
    """COLMAP's incremental mapper, one model at a time (:func:`separate_models`)."""
    with pycolmap.Database.open(str(database_path)) as db:
        names = sorted(image.name for image in db.read_all_images())
    opts.max_num_models = 1
    tries = itertools.count()  # a folder per call

    def map_images(remaining: list[str]):
        opts.image_names = remaining
        folder = out / str(next(tries))
        folder.mkdir(parents=True)
        found = pycolmap.incremental_mapping(database_path, image_dir, folder, opts)
        if not found:
            return None
        model = max(found.values(), key=lambda r: r.num_reg_images())
        return model, {model.images[i].name for i in model.reg_image_ids()}

    return separate_models(names, map_images, opts.min_model_size)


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

    ``incremental`` is COLMAP's mapper, one model at a time (:func:`separate_models`);
    ``global`` is GLOMAP's (pycolmap.global_mapping), faster on large collections. A known camera
    stays fixed in the incremental mapper. ``num_threads`` 1 makes runs reproducible (see
    :func:`mapper_options`), -1 uses every core.
    """
    tmp = sparse_dir.with_name(sparse_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if mapper == "global":
        opts = global_options(num_images, seed, num_threads)
        models = list(pycolmap.global_mapping(database_path, image_dir, tmp / "raw", opts).values())
    else:
        opts = mapper_options(num_images, seed, fix_intrinsics, num_threads)
        models = incremental_models(database_path, image_dir, tmp / "raw", opts)
    ranked = sorted(models, key=lambda r: (-r.num_reg_images(), -r.num_points3D()))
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
