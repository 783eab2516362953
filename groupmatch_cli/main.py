"""The ``groupmatch`` command: a thin click layer over the library's stage functions.

Every GroupmatchError becomes one line on stderr and its exit code (2 for bad input); no traceback.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from groupmatch.errors import GroupmatchError
from groupmatch.features import describe_changes
from groupmatch.text import of_total, plural

from .common import (
    config_default,
    config_value,
    friendly_errors,
    max_keypoints_default,
    setup_logging,
)

logger = logging.getLogger("groupmatch")


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if w < 16 or h < 16:
        raise click.BadParameter("width and height must be at least 16 pixels")
    return w, h


@click.group(context_settings={"show_default": True})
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
DEVICES = click.Choice(["auto", "cpu", "cuda"])
DEVICE_HELP = "Where the networks run; auto: CUDA when available, else the CPU."
MAX_KEYPOINTS_HELP = f"Keypoints per image. {max_keypoints_default()}"
RESIZE_HELP = "Longest image side for feature extraction, in pixels."

# reconstruct's flags default to None: only a flag given overrides --config's preset; their help
# shows the value a run takes without either (config_default reads it from Config).


@main.command()
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--config",
    "config_path",
    type=click.Path(path_type=Path),
    help="YAML preset (e.g. configs/fast.yaml); the flags given override it "
    "[default: none, the defaults shown here].",
)
@click.option(
    "--features", type=FEATURES, help=f"Local features. {config_default('features.type')}"
)
@click.option("--max-keypoints", type=int, help=MAX_KEYPOINTS_HELP)
@click.option(
    "--resize-max", type=int, help=f"{RESIZE_HELP} {config_default('features.resize_max')}"
)
@click.option(
    "--matcher",
    type=click.Choice(["comatcher", "lightglue", "nn"]),
    help="comatcher: groupwise (CoMatcher); lightglue: pairwise LightGlue; nn: mutual nearest "
    f"neighbours. {config_default('matcher.type')}",
)
@click.option(
    "--pairs",
    type=click.Choice(["retrieval", "exhaustive", "sequential"]),
    help="Which pairs to match: retrieval: those of the overlap estimate (pairs.txt); "
    "exhaustive: every pair; sequential: video frames in name order, each with the next "
    "few frames (the window) and its most similar frames further on (groupmatch frames "
    f"extracts them from a video). {config_default('pairs.mode')}",
)
@click.option(
    "--window",
    type=click.IntRange(min=1),
    help=f"Sequential pairs: the frames matched after each frame. {config_default('pairs.window')}",
)
@click.option(
    "--pairs-file",
    help="hloc pairs list (name0 name1 a line): match only these [default: none, --pairs].",
)
@click.option(
    "--image-list",
    help="File of image names (one a line): use only these [default: every image in IMAGES].",
)
@click.option(
    "--overlap",
    "overlap_path",
    type=click.Path(path_type=Path),
    help="Your own co-visibility (.npy, N x N in [0,1], symmetric) instead of the estimate "
    "[default: none, the estimate].",
)
@click.option(
    "--names",
    "names_path",
    type=click.Path(path_type=Path),
    help="With --overlap: its rows' image names, one a line [default: the images, sorted].",
)
@click.option(
    "--mapper",
    type=click.Choice(["incremental", "global"]),
    help=f"incremental: COLMAP's mapper; global: GLOMAP. {config_default('mapping.mapper')}",
)
@click.option(
    "--camera-model",
    help="COLMAP camera model of one known camera shared by all images, kept fixed "
    "[default: none, intrinsics estimated].",
)
@click.option(
    "--camera-params",
    help='Its parameters in COLMAP\'s order, e.g. "f,cx,cy" [default: none].',
)
@click.option(
    "--camera-mode",
    type=click.Choice(["auto", "per-image"]),
    help="auto: images of one size and EXIF focal length share a camera; per-image: each "
    "image its own (internet photos) " + config_default("camera.mode"),
)
@click.option("--device", type=DEVICES, help=f"{DEVICE_HELP} {config_default('device')}")
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    help="Run features, overlap and matching in this process or as Ray tasks "
    f"{config_default('executor.type')}.",
)
@click.option(
    "--ray-address",
    help="A running Ray cluster (e.g. ray://head:10001, auto); implies --executor ray "
    "[default: none, start a local Ray instance].",
)
@click.option(
    "--seed",
    type=int,
    help=f"Seed of every random step (RANSAC, k-means). {config_default('seed')}",
)
@click.option("--overwrite", is_flag=True, help="Replace groupmatch's files in OUT and start over.")
@click.option(
    "--weights",
    help="Another checkpoint: LightGlue's, or CoMatcher's multi-view blocks; 'untrained' for "
    "CoMatcher's blocks with zero gates [default: DISK-LightGlue; for CoMatcher's blocks the "
    "trained groupmatch/weights/comatcher_disk.pt].",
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
    window,
    pairs_file,
    image_list,
    overlap_path,
    names_path,
    mapper,
    weights,
    camera_model,
    camera_params,
    camera_mode,
    device,
    executor,
    ray_address,
    seed,
    overwrite,
    quiet,
    verbose,
):
    """Reconstruct the photos in IMAGES into OUT (resumes a stopped run)."""
    from groupmatch.config import UNTRAINED, load_config
    from groupmatch.pipeline import matched_by
    from groupmatch.pipeline import reconstruct as run

    setup_logging(verbose=verbose, quiet=quiet)
    if pairs_file is not None:
        pairs = "file"
        pairs_file = str(Path(pairs_file).resolve())
    if image_list is not None:
        image_list = str(Path(image_list).resolve())
    if weights is not None and weights != UNTRAINED:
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
            pairs__window=window,
            pairs__file=pairs_file,
            pairs__overlap=overlap_path,
            pairs__overlap_names=names_path,
            image_list=image_list,
            mapping__mapper=mapper,
            matcher__weights=weights,
            camera__model=camera_model,
            camera__params=camera_params,
            camera__mode=None if camera_mode is None else camera_mode.replace("-", "_"),
            device=device,
            executor__type="ray" if ray_address and not executor else executor,
            executor__address=ray_address,
            seed=seed,
        ),
    )
    summary = run(images, out, config, overwrite=overwrite, progress=not quiet)
    click.echo(
        f"registered {of_total(summary['registered'], summary['total'], 'image')}, "
        f"{plural(summary['num_points3D'], 'point')}, "
        f"track length {summary['mean_track_length']:.2f}, "
        f"{plural(summary['pairs'], 'pair')} ({matched_by(summary)}), "
        f"{plural(summary['num_models'], 'model')} in {out / 'sparse'}"
        + (
            f"; {describe_changes(summary['changes'])} since the last run"
            if summary.get("changes")
            else ""
        )
    )


@main.command()
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--features", type=FEATURES, default=config_value("features.type"), help="Local features."
)
@click.option("--max-keypoints", type=int, help=MAX_KEYPOINTS_HELP)
@click.option(
    "--resize-max", type=int, help=f"{RESIZE_HELP} {config_default('features.resize_max')}"
)
@click.option("--device", type=DEVICES, default=config_value("device"), help=DEVICE_HELP)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace features made with other settings (and the later stages' files in OUT).",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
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
    click.echo(
        f"{plural(len(names), 'image')} in {path}"
        + (f", {len(skipped)} skipped" if skipped else "")
    )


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
    far_off = metrics["rot_err_above_30deg"]
    click.echo(
        f"registered {metrics['registered']}/{metrics['total']}, "
        f"rotation error median {metrics['rot_err_median_deg']:.3f} deg "
        f"(max {metrics['rot_err_max_deg']:.3f}; above 30: "
        f"{'-' if far_off is None else far_off}), "
        f"centre error {metrics['center_err_median']:.4f}, "
        f"AUC@5/10/20 {metrics['auc5']:.1f}/{metrics['auc10']:.1f}/{metrics['auc20']:.1f}"
    )


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--images", "num_images", type=click.IntRange(min=1), default=20, help="Number of views."
)
@click.option("--seed", type=int, default=0, help="Seed of the scene and the cameras.")
@click.option(
    "--preset",
    type=click.Choice(["easy", "occluded", "repetitive"]),
    default="easy",
    help="easy: a few boxes in a room; occluded: many boxes and pillars; repetitive: identical "
    "objects sharing one texture.",
)
@click.option(
    "--textures",
    type=click.Path(path_type=Path),
    help="Folder of photos to texture with [default: procedural textures].",
)
@click.option("--size", default="640x480", help="Image size, WIDTHxHEIGHT.")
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
    click.echo(f"{plural(num_images, 'image')} in {out / 'images'}, ground truth in {out / 'gt'}")


@main.command()
@click.argument("video", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--fps",
    type=click.FloatRange(min=0, min_open=True),
    default=2.0,
    show_default=True,
    help="Frames a second to keep: the sharpest of each 1/FPS seconds.",
)
@click.option(
    "--max-frames",
    type=click.IntRange(min=1),
    default=None,
    help="Stop after this many frames [default: the whole video].",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@friendly_errors
def frames(video, out, fps, max_frames, quiet):
    """Extract the frames of VIDEO into the folder OUT, to reconstruct with --pairs sequential."""
    from groupmatch.video import extract_frames

    paths = extract_frames(video, out, fps=fps, max_frames=max_frames, progress=not quiet)
    click.echo(
        f"{plural(len(paths), 'frame')} of {video} in {out}: reconstruct them with "
        f"groupmatch reconstruct {out} OUT --pairs sequential"
    )


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--min-overlap",
    type=float,
    default=None,
    help="Pairs outside the shortlist sharing at least this overlap are matched too "
    f"[default: what OUT recorded, else {config_value('pairs.min_overlap')}].",
)
@click.option(
    "--top-k",
    type=int,
    default=None,
    help="Most similar images (VLAD) of each image checked, above 30 images "
    f"[default: what OUT recorded, else {config_value('pairs.top_k')}].",
)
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
    click.echo(f"{plural(len(pairs), 'pair')} of {plural(n, 'image')} in {out / 'pairs.txt'}")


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
    help="Image names, one a line, in the matrix's row order [default: 0..N-1].",
)
@click.option(
    "--theta-min",
    type=float,
    default=config_value("grouping.theta_min"),
    help="A candidate joins a group with a score above this...",
)
@click.option(
    "--theta-max",
    type=float,
    default=config_value("grouping.theta_max"),
    help="... and below this.",
)
@click.option(
    "--max-size",
    type=int,
    default=config_value("grouping.max_size"),
    help="Most images in a group.",
)
@click.option(
    "--min-overlap",
    type=float,
    default=config_value("pairs.min_overlap"),
    help="Pairs with overlap above this are edges of the graph.",
)
@click.option(
    "--score-norm",
    type=click.Choice(["group", "degree"]),
    default=config_value("grouping.score_norm"),
    help="degree: the paper as printed; group: the mean overlap with the members a candidate "
    "sees (docs/pipeline.md).",
)
@click.option(
    "--require-covisible/--any-covisible",
    default=config_value("grouping.require_covisible"),
    help="A candidate needs an edge to every member (Algorithm 1), or to one.",
)
@click.option(
    "--symmetrize",
    type=click.Choice(["error", "mean", "max"]),
    default="error",
    help="An asymmetric matrix: error (a slight asymmetry is averaged, with a warning), mean: "
    "(O + O.T) / 2, max: max(O, O.T).",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path),
    default=Path("groups.json"),
    help="The groups file to write.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an -o file that holds other groups; when -o is a run's OUT/groups.json, also "
    "the later stages' files there.",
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

    An -o file that holds other groups is replaced only with --overwrite. Into a run's
    OUT/groups.json, the rule of a rerun applies: groups made with other settings or inputs are
    replaced only with --overwrite, which also removes the later stages' files."""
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
    with grouping_records(
        output, overlap_path, names_path, symmetrize, params, overwrite
    ) as in_run:
        replace = overwrite or in_run
        path = run(
            overlap_path, names_path, output, symmetrize=symmetrize, replace=replace, **params
        )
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
@click.option(
    "--steps",
    type=int,
    help="Stop after this many steps in total (resumable) [default: the configuration's steps].",
)
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    help="Where to train [default: the configuration's train.device].",
)
@click.option(
    "--batch-groups",
    type=int,
    help="Groups per step (e.g. 8 on a GPU) [default: the configuration's optim.batch_groups].",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option(
    "--status",
    "show_status",
    is_flag=True,
    help="Print where the configuration's run stands (steps, time left, every validation "
    "against LightGlue, the best step) from its log, and exit; safe while it trains.",
)
@friendly_errors
def train(config_path, restart, steps, device, batch_groups, quiet, show_status):
    """Train CoMatcher's multi-view modules (resumes from its last checkpoint)."""
    if show_status:
        given = [
            flag
            for flag, value in [
                ("--restart", restart),
                ("--steps", steps is not None),
                ("--device", device),
                ("--batch-groups", batch_groups),
            ]
            if value
        ]
        if given:  # a flag that would change the run, given with one that only reads its log
            raise GroupmatchError(
                f"--status only reads the run's log: drop {' and '.join(given)} "
                "(or drop --status to train)"
            )
        from groupmatch.training.curves import status

        click.echo("\n".join(status(config_path)))
        return
    from groupmatch.training.train import train as run

    overrides: dict = {}
    if device:
        overrides["train"] = {"device": device}
    if batch_groups:
        overrides["optim"] = {"batch_groups": batch_groups}
    path = run(
        config_path,
        resume=not restart,
        overrides=overrides,
        stop_after=steps,
        progress=not quiet,
    )
    click.echo(f"weights: {path}")


from .tools import export, report, viz  # noqa: E402  (commands defined in their own module)

main.add_command(export)
main.add_command(viz)
main.add_command(report)

if __name__ == "__main__":
    main()
