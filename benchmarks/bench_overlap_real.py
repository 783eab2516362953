"""The overlap estimate on real scenes against the D2-Net overlap of a reference reconstruction.

The reference ``R[i, j]`` is the D2-Net / MegaDepth overlap of a finished reconstruction with the
true intrinsics: 3D points seen in both images over the points of the image that sees fewer
(``evaluate.model_covisibility``). Give one or more reference runs per scene (an OUT of
``reconstruct``, or a COLMAP run of bench_reconstruct.py, whose model is ``sparse/<best>``).
The estimate is the overlap stage on the ``features.h5`` of ``--features-from`` (default: the
first reference run that has one), with the default settings and each variant of ``--variants``.

Per scene, estimate and reference: Spearman over all pairs, mean absolute error, the share of
pairs inside (theta_min, theta_max) for both, the recall of pairs with a reference overlap
>= 0.1 among the estimate's pairs >= min_overlap, and the groups (default grouping).

    .venv/bin/python benchmarks/bench_overlap_real.py \\
        --scene fountain-P11 out/bench/runs/fountain-P11/disk_lightglue \\
                             out/bench/runs/fountain-P11/colmap
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from groupmatch.evaluate import load_model, model_covisibility
from groupmatch.grouping import default_params, group_images
from groupmatch.io import list_feature_names
from groupmatch.retrieval import estimate_overlap

ROOT = Path(__file__).resolve().parents[1]


def best_model(run: Path) -> Path:
    """The model with the most registered images under ``run/sparse``."""
    models = [p for p in sorted((run / "sparse").iterdir()) if p.is_dir()]
    if not models:
        raise SystemExit(f"{run}/sparse holds no model")
    return max(models, key=lambda p: load_model(p, "model").num_reg_images())


def agreement(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """Spearman, mean abs. error, band shares and recall over the pairs i < j."""
    iu = np.triu_indices(len(estimate), 1)
    est, ref = estimate[iu], reference[iu]
    lo, hi, keep = default_params["theta_min"], default_params["theta_max"], 0.1
    covisible = ref >= 0.1
    return {
        "spearman": float(spearmanr(est, ref).statistic),
        "mae": float(np.abs(est - ref).mean()),
        "band_estimate": float(((est > lo) & (est < hi)).mean()),
        "band_reference": float(((ref > lo) & (ref < hi)).mean()),
        "recall@0.1": float((est[covisible] >= keep).mean()) if covisible.any() else float("nan"),
    }


def group_summary(overlap: np.ndarray) -> str:
    groups = group_images(overlap)
    sizes = Counter(len(g) for g in groups)
    covered = sum(len(g) for g in groups if len(g) > 1) / len(overlap)
    hist = " ".join(f"{k}:{sizes[k]}" for k in sorted(sizes))
    return f"{len(groups)} ({hist}; {covered:.0%} in 2+)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--scene",
        nargs="+",
        action="append",
        required=True,
        metavar=("NAME", "RUN"),
        help="A scene name and its reference runs (repeat the flag per scene).",
    )
    parser.add_argument("--features-from", type=Path, help="OUT whose features.h5 to estimate on.")
    parser.add_argument(
        "--variants",
        nargs="*",
        default=['{"third_views": false}'],
        help="JSON overlap settings to compare with the default.",
    )
    parser.add_argument("--json", type=Path, help="Also write the rows here.")
    args = parser.parse_args()

    print(
        "| scene | reference | estimate | Spearman | MAE | in band (est. / ref.) "
        "| recall@0.1 | groups (estimate) | groups (reference) | overlap s |"
    )
    print("|" + "---|" * 10)
    rows = []
    for scene, *runs in args.scene:
        runs = [Path(r) for r in runs]
        source = args.features_from or next(r for r in runs if (r / "features.h5").is_file())
        names = list_feature_names(source / "features.h5")
        estimates = {}
        for label in ["default", *args.variants]:
            conf = {} if label == "default" else json.loads(label)
            start = time.perf_counter()
            estimates[label] = (estimate_overlap(source / "features.h5", names, conf), start)
            estimates[label] = (estimates[label][0], time.perf_counter() - start)
        for run in runs:
            reference = model_covisibility(best_model(run), names)
            for label, (estimate, seconds) in estimates.items():
                m = agreement(estimate, reference)
                row = {"scene": scene, "reference": str(run), "estimate": label, **m}
                rows.append(row)
                print(
                    f"| {scene} | {run.name} | {label} | {m['spearman']:.2f} | {m['mae']:.3f} "
                    f"| {m['band_estimate']:.2f} / {m['band_reference']:.2f} "
                    f"| {m['recall@0.1']:.2f} | {group_summary(estimate)} "
                    f"| {group_summary(reference)} | {seconds:.1f} |",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
