"""Check that synthetic scenes are matchable: COLMAP's own SIFT pipeline on a rendered scene.

    python benchmarks/check_synth_colmap.py --seed 7 --num-images 20

Renders the scene, runs pycolmap feature extraction (the true PINHOLE camera, shared and fixed),
exhaustive matching (mutual nearest neighbours; ``--no-ratio`` turns off the ratio test) and
incremental mapping, then prints how many images registered and the rotation errors against the
ground truth after the best global rotation alignment.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from groupmatch.synthetic import synthesize
from groupmatch.synthetic.geometry import load_ground_truth


def rotation_errors(rec: pycolmap.Reconstruction, gt: dict[str, dict]) -> dict[str, float]:
    """Per registered image, degrees between estimated and true rotation, up to one global
    rotation (the chordal mean of R_est^T R_gt over all images)."""
    pairs = []
    for image in rec.images.values():
        if image.has_pose and image.name in gt:
            R_est = image.cam_from_world().rotation.matrix()
            pairs.append((image.name, R_est, gt[image.name]["R"]))
    if not pairs:
        return {}
    U, _, Vt = np.linalg.svd(sum(R_est.T @ R_gt for _, R_est, R_gt in pairs))
    Q = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    errors = {}
    for name, R_est, R_gt in pairs:
        cos = (np.trace(R_est @ Q @ R_gt.T) - 1) / 2
        errors[name] = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return errors


def run(scene: Path, work: Path, max_features: int, ratio: bool) -> dict:
    gt = load_ground_truth(scene)
    K = next(iter(gt.values()))["K"]
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(str(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = max_features
    t0 = time.time()
    pycolmap.extract_features(
        database,
        scene / "images",
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.sift.cross_check = True
    if not ratio:
        matching.sift.max_ratio = 1.0
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    (work / "sparse").mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(database, scene / "images", work / "sparse", options)
    elapsed = time.time() - t0
    if not recs:
        return {"registered": 0, "num_images": len(gt), "seconds": elapsed}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    errors = rotation_errors(rec, gt)
    out = {
        "registered": rec.num_reg_images(),
        "num_images": len(gt),
        "models": len(recs),
        "median_rot_err_deg": float(np.median(list(errors.values()))),
        "max_rot_err_deg": float(np.max(list(errors.values()))),
        "seconds": elapsed,
    }
    sim = pycolmap.align_reconstructions_via_proj_centers(
        rec, pycolmap.Reconstruction(scene / "gt"), 0.5
    )
    if sim is not None:
        rec.transform(sim)
        cerr = [
            np.linalg.norm(img.projection_center() - gt_centre(gt[img.name]))
            for img in rec.images.values()
            if img.has_pose
        ]
        out["median_centre_err_m"] = float(np.median(cerr))
    return out


def gt_centre(g: dict) -> np.ndarray:
    return -g["R"].T @ g["t"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--num-images", type=int, default=20)
    parser.add_argument("--preset", default="easy")
    parser.add_argument("--max-features", type=int, default=8192)
    parser.add_argument("--no-ratio", action="store_true", help="mutual NN only, no ratio test")
    parser.add_argument("--textures", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None, help="keep the scene here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = args.out or Path(tmp) / "scene"
        t0 = time.time()
        synthesize(
            scene, args.num_images, seed=args.seed, preset=args.preset, textures=args.textures
        )
        render_s = time.time() - t0
        result = run(scene, Path(tmp), args.max_features, not args.no_ratio)
    result["render_seconds_per_image"] = render_s / args.num_images
    for key, value in result.items():
        print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
