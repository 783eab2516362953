"""Time and peak memory of the overlap stage (groupmatch.retrieval) as the collection grows.

Rendering and extracting 200 images would dominate the run, so the features are simulated: a
textured wall of 3D points, each with its own random RootSIFT-like descriptor, seen by cameras
moving along it (each image sees a band of the wall that it shares with its ~10 neighbours on
either side), projected through a pinhole camera with pixel noise; every image also gets 30% of
clutter features that appear nowhere else. The retrieval, shortlist and geometric check then do
exactly the work they would do on real features of that many images and keypoints.

    .venv/bin/python benchmarks/bench_overlap.py [--sizes 20 50 100 200] [--keypoints 1024]
    .venv/bin/python benchmarks/bench_overlap.py --features out/x/features.h5   # real features

Peak memory is what Python and NumPy allocate during the estimate (tracemalloc; OpenCV's own
buffers are not counted), measured in a second run so that tracing does not inflate the time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import h5py
import numpy as np

from groupmatch import retrieval
from groupmatch.io import list_feature_names, write_features

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0


def simulate_features(path: Path, num_images: int, num_keypoints: int, seed: int = 0) -> None:
    """Write features of ``num_images`` cameras moving along a wall (see the module docstring)."""
    rng = np.random.default_rng(seed)
    depth, step = 10.0, 0.6  # a view is ~12.8 units wide at this depth: ~20 views see a point
    length = step * num_images + 2 * depth
    density = 0.7 * num_keypoints / (WIDTH / FOCAL * depth * HEIGHT / FOCAL * depth)
    num_points = int(density * length * HEIGHT / FOCAL * depth * 1.2)
    points = np.stack(
        [
            rng.uniform(-depth, length - depth, num_points),
            rng.uniform(-0.6, 0.6, num_points) * HEIGHT / FOCAL * depth,
            depth + rng.normal(scale=0.5, size=num_points),  # not planar: F is well defined
        ],
        -1,
    )
    descriptors = np.abs(rng.normal(size=(num_points, 128))).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    with h5py.File(path, "w") as fd:
        for i in range(num_images):
            yaw = rng.normal(scale=0.05)
            rot = np.array(
                [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
            )
            cam = (points - np.array([i * step, 0, 0])) @ rot.T
            uv = FOCAL * cam[:, :2] / cam[:, 2:] + np.array([WIDTH / 2, HEIGHT / 2])
            seen = (uv[:, 0] > 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] > 0) & (uv[:, 1] < HEIGHT)
            seen = np.flatnonzero(seen)
            seen = seen[rng.random(len(seen)) < 0.8]  # detector repeatability
            num_clutter = max(num_keypoints - len(seen), int(0.3 * num_keypoints))
            kpts = np.concatenate(
                [
                    uv[seen] + rng.normal(scale=0.7, size=(len(seen), 2)),
                    rng.uniform((0, 0), (WIDTH, HEIGHT), (num_clutter, 2)),
                ]
            )
            desc = np.concatenate(
                [
                    descriptors[seen] + rng.normal(scale=0.02, size=(len(seen), 128)),
                    np.abs(rng.normal(size=(num_clutter, 128))),
                ]
            )
            keep = rng.permutation(len(kpts))[:num_keypoints]
            write_features(
                fd,
                f"img{i:04d}.png",
                {
                    "keypoints": kpts[keep],
                    "descriptors": desc[keep],
                    "scores": rng.random(len(keep)),
                    "image_size": np.array([WIDTH, HEIGHT]),
                },
            )


def measure(features: Path, conf: dict) -> dict[str, float]:
    names = list_feature_names(features)
    start = time.perf_counter()
    candidates = retrieval.candidate_pairs(features, names, conf)
    overlap = retrieval.estimate_overlap(features, names, conf, candidates=candidates)
    seconds = time.perf_counter() - start
    tracemalloc.start()
    retrieval.estimate_overlap(features, names, conf)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    n = len(names)
    return {
        "images": n,
        "seconds": seconds,
        "peak_mib": peak / 2**20,
        "pairs_kept": len(
            retrieval.pairs_to_match(overlap, names, candidates, conf["min_overlap"])
        ),
        "pairs_all": n * (n - 1) // 2,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100, 200])
    parser.add_argument("--keypoints", type=int, default=1024)
    parser.add_argument("--features", type=Path, help="time on this features.h5 instead")
    parser.add_argument("--top-k", type=int, default=retrieval.default_conf["top_k"])
    args = parser.parse_args()
    conf = {**retrieval.default_conf, "top_k": args.top_k}

    rows = []
    if args.features:
        rows.append(measure(args.features, conf))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for n in args.sizes:
                path = Path(tmp) / f"features{n}.h5"
                simulate_features(path, n, args.keypoints)
                rows.append(measure(path, conf))
                print(f"  done N={n}", flush=True)
    print(
        f"top_k={conf['top_k']} exhaustive_below={conf['exhaustive_below']} "
        f"num_check_features={conf['num_check_features']} keypoints/image={args.keypoints}"
    )
    header = ("N", "time s", "s/image", "peak MiB", "pairs kept", "all pairs")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (5, 8, 8, 9, 11, 10), strict=True)))
    for r in rows:
        print(
            f"{r['images']:>5} {r['seconds']:>8.2f} {r['seconds'] / r['images']:>8.3f} "
            f"{r['peak_mib']:>9.1f} {r['pairs_kept']:>11} {r['pairs_all']:>10}"
        )


if __name__ == "__main__":
    main()
