"""The overlap estimate on the real scenes against a proxy of the true co-visibility.

The real scenes have true cameras but no depth, so the truth is approximated from a finished
reconstruction of each scene (an ``OUT`` of ``reconstruct``, e.g. from bench_reconstruct.py):
its 3D points, moved into the ground-truth frame by a similarity on the camera centres, are
projected into every true camera. ``T[i, j]`` is the mean, over the 8 x 8 grid cells of image i
that observe points, of the share of those points that land in front of camera j and inside
its frame. Occlusion is ignored, so T is an upper bound, and only points reconstructed from two
or more views count, which also favours overlap. The estimate is the overlap stage on that
OUT's ``features.h5``, with and without propagation.

    .venv/bin/python benchmarks/bench_overlap_real.py                # the runs of bench_reconstruct
    .venv/bin/python benchmarks/bench_overlap_real.py --runs out/bench/runs --method disk_lightglue
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pycolmap
from scipy.stats import spearmanr

from groupmatch.grouping import default_params, group_images
from groupmatch.io import list_feature_names
from groupmatch.retrieval import estimate_overlap

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
GRID = 8


def proxy_overlap(model_dir: Path, gt_dir: Path) -> tuple[list[str], np.ndarray]:
    """(names, T) with T (N, N) as in the module docstring, rows in name order."""
    rec, gt = pycolmap.Reconstruction(str(model_dir)), pycolmap.Reconstruction(str(gt_dir))
    spread = np.median([np.linalg.norm(im.projection_center()) for im in gt.images.values()])
    sim = pycolmap.align_reconstructions_via_proj_centers(rec, gt, 0.1 * spread)
    if sim is None:
        raise SystemExit(f"cannot align {model_dir} to {gt_dir}")
    rec.transform(sim)
    true_images = {im.name: im for im in gt.images.values()}
    names = sorted(true_images)
    by_name = {im.name: im for im in rec.images.values()}
    out = np.eye(len(names))
    for i, name in enumerate(names):
        if name not in by_name:
            continue
        obs = [p for p in by_name[name].points2D if p.has_point3D()]
        xy = np.array([p.xy for p in obs])
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in obs])
        cam = gt.cameras[true_images[name].camera_id]
        cell = max(cam.width, cam.height) / GRID
        cells = (xy[:, 1] // cell).astype(int) * (GRID + 1) + (xy[:, 0] // cell).astype(int)
        for j, other in enumerate(names):
            if i == j:
                continue
            image = true_images[other]
            camera = gt.cameras[image.camera_id]
            pose = image.cam_from_world()
            local = xyz @ np.asarray(pose.rotation.matrix()).T + np.asarray(pose.translation)
            K = camera.calibration_matrix()
            z = np.maximum(local[:, 2], 1e-9)
            u = K[0, 0] * local[:, 0] / z + K[0, 2]
            v = K[1, 1] * local[:, 1] / z + K[1, 2]
            seen = (
                (local[:, 2] > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            )
            out[i, j] = np.mean([seen[cells == c].mean() for c in np.unique(cells)])
    return names, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["fountain-P11", "Herz-Jesus-P8"])
    parser.add_argument("--runs", type=Path, default=ROOT / "out" / "bench" / "runs")
    parser.add_argument("--method", default="disk_lightglue", help="the run folder per scene")
    args = parser.parse_args()

    theta_max = default_params["theta_max"]
    print(
        "| scene | estimate | Spearman vs proxy | mean abs. error | pairs > theta_max (estimate"
        " / proxy) | groups (group norm) |"
    )
    print("|---|---|---|---|---|---|")
    for scene in args.scenes:
        run = args.runs / scene / args.method
        names, truth = proxy_overlap(run / "sparse" / "0", DATASETS / scene / "gt")
        if list_feature_names(run / "features.h5") != names:
            raise SystemExit(f"{run}/features.h5 does not hold the images of {scene}")
        iu = np.triu_indices(len(names), 1)
        true_sym = np.maximum(truth, truth.T)[iu]
        for label, conf in (("default", {}), ("no propagation", {"propagation_hops": 0})):
            estimate = estimate_overlap(run / "features.h5", names, conf)
            est_sym = np.maximum(estimate, estimate.T)[iu]
            groups = group_images(estimate)
            sizes = sorted((len(g) for g in groups), reverse=True)
            print(
                f"| {scene} | {label} | {spearmanr(est_sym, true_sym).statistic:.2f} "
                f"| {np.abs(est_sym - true_sym).mean():.2f} "
                f"| {(est_sym > theta_max).mean():.2f} / {(true_sym > theta_max).mean():.2f} "
                f"| {len(groups)} (sizes {'-'.join(map(str, sizes))}) |",
                flush=True,
            )


if __name__ == "__main__":
    main()
