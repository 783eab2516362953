"""The ``groupmatch`` command: a thin click layer over the library's stage functions.

Every GroupmatchError becomes one line on stderr and its exit code (2 for bad input); no traceback.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from groupmatch.errors import GroupmatchError

from .common import friendly_errors, setup_logging

logger = logging.getLogger("groupmatch")


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if w < 16 or h < 16:
        raise click.BadParameter("width and height must be at least 16 pixels")
    return w, h


@click.group()
@click.version_option(package_name="groupmatch")
def main() -> None:
    """Groupwise multi-view matching (CoMatcher) from photos to COLMAP reconstructions."""


def _overrides(**values) -> dict:
    """Nested config overrides from flags; ``None`` means the flag was not given."""
    out: dict = {}
    for dotted, value in values.items():
        if value is None:
            continue
        section, _, key = dotted.partition("__")
        if key:
            out.setdefault(section, {})[key] = value
        else:
            out[section] = value
    return out


FEATURES = click.Choice(["disk", "sift"])


@main.command()
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--config", "config_path", type=click.Path(path_type=Path), help="YAML preset.")
@click.option("--features", type=FEATURES, help="Local features (default disk).")
@click.option("--max-keypoints", type=int, help="Keypoints per image.")
@click.option("--resize-max", type=int, help="Longest image side for feature extraction.")
@click.option("--matcher", type=click.Choice(["comatcher", "lightglue", "nn"]))
@click.option("--pairs", type=click.Choice(["retrieval", "exhaustive"]), help="Which pairs.")
@click.option("--pairs-file", help="hloc pairs list (name0 name1 a line): match only these.")
@click.option("--image-list", help="File of image names (one a line): use only these.")
@click.option(
    "--overlap",
    "overlap_path",
    type=click.Path(path_type=Path),
    help="Your own co-visibility (.npy, N x N in [0,1], symmetric) instead of the estimate.",
)
@click.option(
    "--names",
    "names_path",
    type=click.Path(path_type=Path),
    help="With --overlap: its rows' image names, one a line [default: the images, sorted].",
)
@click.option("--mapper", type=click.Choice(["incremental", "global"]), help="COLMAP or GLOMAP.")
@click.option("--camera-model", help="COLMAP camera model of one known, shared camera.")
@click.option("--camera-params", help='Its parameters in COLMAP\'s order, e.g. "f,cx,cy".')
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]))
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    help="Run features, overlap and matching in this process (default) or as Ray tasks.",
)
@click.option("--ray-address", help="A running Ray cluster (e.g. ray://head:10001, auto).")
@click.option("--seed", type=int)
@click.option("--overwrite", is_flag=True, help="Replace groupmatch's files in OUT and start over.")
@click.option(
    "--weights", help="Another checkpoint: LightGlue's, or CoMatcher's multi-view blocks."
)
@click.option("--quiet", is_flag=True, help="No progress bars, warnings and errors only.")
@click.option("--verbose", is_flag=True, help="Debug messages too.")
@friendly_errors
def reconstruct(
    images,
    out,
    config_path,
    features,
    max_keypoints,
    resize_max,
    matcher,
    pairs,
    pairs_file,
    image_list,
    overlap_path,
    names_path,
    mapper,
    weights,
    camera_model,
    camera_params,
    device,
    executor,
    ray_address,
    seed,
    overwrite,
    quiet,
    verbose,
):
    """Reconstruct the photos in IMAGES into OUT (resumes a stopped run)."""
    from groupmatch.config import load_config
    from groupmatch.pipeline import matched_by
    from groupmatch.pipeline import reconstruct as run

    setup_logging(verbose=verbose, quiet=quiet)
    if pairs_file is not None:
        pairs = "file"
        pairs_file = str(Path(pairs_file).resolve())
    if image_list is not None:
        image_list = str(Path(image_list).resolve())
    if weights is not None:
        weights = str(Path(weights).resolve())
    if names_path is not None and overlap_path is None:
        raise GroupmatchError("--names lists the rows of --overlap: pass --overlap O.npy too")
    overlap_path = None if overlap_path is None else str(overlap_path.resolve())
    names_path = None if names_path is None else str(names_path.resolve())
    config = load_config(
        config_path,
        _overrides(
            features__type=features,
            features__max_keypoints=max_keypoints,
            features__resize_max=resize_max,
            matcher__type=matcher,
            pairs__mode=pairs,
            pairs__file=pairs_file,
            pairs__overlap=overlap_path,
            pairs__overlap_names=names_path,
            image_list=image_list,
            mapping__mapper=mapper,
            matcher__weights=weights,
            camera__model=camera_model,
            camera__params=camera_params,
            device=device,
            executor__type="ray" if ray_address and not executor else executor,
            executor__address=ray_address,
            seed=seed,
        ),
    )
    summary = run(images, out, config, overwrite=overwrite, progress=not quiet)
    click.echo(
        f"registered {summary['registered']}/{summary['total']} images, "
        f"{summary['num_points3D']} points, track length {summary['mean_track_length']:.2f}, "
        f"{summary['pairs']} pairs ({matched_by(summary)}), "
        f"{summary['num_models']} model(s) in {out / 'sparse'}"
    )


@main.command()
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--features", type=FEATURES, default="disk", show_default=True)
@click.option("--max-keypoints", type=int)
@click.option("--resize-max", type=int)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace features made with other settings (and the later stages' files in OUT).",
)
@click.option("--quiet", is_flag=True)
@friendly_errors
def extract(images, out, features, max_keypoints, resize_max, device, overwrite, quiet):
    """Extract local features of IMAGES into OUT/features.h5 only (resumes a stopped run)."""
    from groupmatch.config import load_config
    from groupmatch.pipeline import extract_into

    config = load_config(
        None,
        _overrides(
            features__type=features,
            features__max_keypoints=max_keypoints,
            features__resize_max=resize_max,
            device=device,
        ),
    )
    path, names, skipped = extract_into(images, out, config, overwrite, progress=not quiet)
    click.echo(f"{len(names)} images in {path}" + (f", {len(skipped)} skipped" if skipped else ""))


@main.command()
@click.argument("model", type=click.Path(path_type=Path))
@click.option("--gt", required=True, type=click.Path(path_type=Path), help="Ground-truth model.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@friendly_errors
def evaluate(model, gt, as_json):
    """Compare the COLMAP model in MODEL with the ground truth in GT."""
    from groupmatch.evaluate import evaluate as run
    from groupmatch.mapping import finite_or_none

    metrics = run(model, gt)
    if as_json:  # strict JSON: undefined errors (inf, nan) are null
        safe = {k: finite_or_none(v) if isinstance(v, float) else v for k, v in metrics.items()}
        click.echo(json.dumps(safe, indent=2, allow_nan=False))
        return
    click.echo(
        f"registered {metrics['registered']}/{metrics['total']}, "
        f"rotation error median {metrics['rot_err_median_deg']:.3f} deg "
        f"(max {metrics['rot_err_max_deg']:.3f}), "
        f"centre error {metrics['center_err_median']:.4f}, "
        f"AUC@5/10/20 {metrics['auc5']:.1f}/{metrics['auc10']:.1f}/{metrics['auc20']:.1f}"
    )


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--images", "num_images", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--preset",
    type=click.Choice(["easy", "occluded", "repetitive"]),
    default="easy",
    show_default=True,
)
@click.option(
    "--textures", type=click.Path(path_type=Path), help="Folder of photos to texture with."
)
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT")
@click.option(
    "--spacing",
    type=click.FloatRange(min=0, max=120, min_open=True),
    default=None,
    help="Degrees between neighbouring views; more than one turn goes on further rings "
    "[default: 10, or 360/images if smaller].",
)
@friendly_errors
def synth(out, num_images, seed, preset, textures, size, spacing):
    """Render a synthetic scene with ground truth into OUT."""
    from groupmatch.synthetic import synthesize

    try:
        width, height = _size(size)
    except click.BadParameter as exc:
        raise GroupmatchError(f"--size: {exc.message}") from None
    synthesize(
        out,
        num_images=num_images,
        seed=seed,
        preset=preset,
        textures=textures,
        size=(width, height),
        spacing=spacing,
    )
    click.echo(f"{num_images} images in {out / 'images'}, ground truth in {out / 'gt'}")


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--min-overlap", type=float, default=None, help="Pairs above this are matched.")
@click.option("--top-k", type=int, default=None, help="Neighbours of each image checked.")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Recompute, replacing an estimate made with other settings (and the later stages' "
    "files in OUT).",
)
@friendly_errors
def overlap(out, min_overlap, top_k, overwrite):
    """Estimate co-visibility from OUT/features.h5: overlap.npy, images.txt, pairs.txt.

    Settings not given are those OUT recorded (the defaults for a new estimate)."""
    from groupmatch.config import load_config
    from groupmatch.pipeline import overlap_into

    flags = _overrides(pairs__min_overlap=min_overlap, pairs__top_k=top_k)
    load_config(None, flags)  # their ranges, before anything else
    pairs = overlap_into(out, flags.get("pairs"), overwrite)
    n = len((out / "images.txt").read_text(encoding="utf-8").splitlines())
    click.echo(f"{len(pairs)} pairs of {n} images in {out / 'pairs.txt'}")


@main.command()
@click.option(
    "--overlap",
    "overlap_path",
    required=True,
    type=click.Path(path_type=Path),
    help="N x N co-visibility matrix (.npy) in [0,1].",
)
@click.option(
    "--names",
    "names_path",
    type=click.Path(path_type=Path),
    help="Image names, one a line, in the matrix's row order (default 0..N-1).",
)
@click.option("--theta-min", type=float, default=0.3, show_default=True)
@click.option("--theta-max", type=float, default=0.7, show_default=True)
@click.option("--max-size", type=int, default=4, show_default=True)
@click.option(
    "--min-overlap",
    type=float,
    default=0.1,
    show_default=True,
    help="Pairs with overlap above this are edges of the graph.",
)
@click.option(
    "--score-norm",
    type=click.Choice(["group", "degree"]),
    default="group",
    show_default=True,
    help="degree: the paper as printed; group: see the README.",
)
@click.option(
    "--require-covisible/--any-covisible",
    default=True,
    show_default=True,
    help="A candidate needs an edge to every member (Algorithm 1), or to one.",
)
@click.option(
    "--symmetrize",
    type=click.Choice(["error", "mean", "max"]),
    default="error",
    show_default=True,
    help="What to do with an asymmetric matrix.",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path),
    default=Path("groups.json"),
    show_default=True,
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="-o is a run's OUT/groups.json: replace groups made otherwise (and the later stages' "
    "files there).",
)
@friendly_errors
def group(
    overlap_path,
    names_path,
    theta_min,
    theta_max,
    max_size,
    min_overlap,
    score_norm,
    require_covisible,
    symmetrize,
    output,
    overwrite,
):
    """Partition images into groups (the paper's Algorithm 1) from an overlap matrix.

    Into a run's OUT/groups.json, the rule of a rerun applies: groups made with other settings
    or inputs are replaced only with --overwrite, which also removes the later stages' files."""
    from groupmatch.grouping import read_groups, run, summarize_groups
    from groupmatch.io import check_output_file
    from groupmatch.pipeline import grouping_records

    check_output_file(output, "-o")
    params = {
        "theta_min": theta_min,
        "theta_max": theta_max,
        "max_size": max_size,
        "min_overlap": min_overlap,
        "score_norm": score_norm,
        "require_covisible": require_covisible,
    }
    with grouping_records(output, overlap_path, names_path, symmetrize, params, overwrite):
        path = run(overlap_path, names_path, output, symmetrize=symmetrize, **params)
    groups, _ = read_groups(path)
    click.echo(f"{summarize_groups(groups)}; written to {path}")


@main.command()
@click.option(
    "--config",
    "config_path",
    required=True,
    type=click.Path(path_type=Path),
    help="Training configuration, e.g. configs/train_comatcher.yaml.",
)
@click.option("--restart", is_flag=True, help="Ignore an existing checkpoint and start over.")
@click.option("--steps", type=int, help="Stop after this many steps in total (resumable).")
@click.option("--quiet", is_flag=True)
@friendly_errors
def train(config_path, restart, steps, quiet):
    """Train CoMatcher's multi-view modules (resumes from its last checkpoint)."""
    from groupmatch.training.train import train as run

    path = run(config_path, resume=not restart, stop_after=steps, progress=not quiet)
    click.echo(f"weights: {path}")


from .tools import export, report, viz  # noqa: E402  (commands defined in their own module)

main.add_command(export)
main.add_command(viz)
main.add_command(report)

if __name__ == "__main__":
    main()
