"""Commands on a finished run: ``export``, ``viz matches|groups|tracks`` and ``report``.

groupmatch_cli/main.py registers them: ``main.add_command(export)``, ``main.add_command(viz)``,
``main.add_command(report)``.
"""

from __future__ import annotations

from pathlib import Path

import click

from groupmatch.text import plural

from .common import friendly_errors

PATH = click.Path(path_type=Path)
IMAGES = "The photo folder given to reconstruct"
IMAGES_DEFAULT = "[default: the one OUT records]"
IMAGES_HELP = f"{IMAGES} {IMAGES_DEFAULT}."
MODEL_HELP = "Which model of OUT/sparse/ (0: the largest)."


@click.command()
@click.argument("out", type=PATH)
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["colmap-text", "ply", "nerfstudio"]),
    help="colmap-text: a model folder; ply: coloured points; nerfstudio: transforms.json folder.",
)
@click.option("-o", "--output", required=True, type=PATH, help="Folder (or .ply file) to write.")
@click.option("--model", type=click.IntRange(min=0), default=0, help=MODEL_HELP)
@click.option(
    "--images", "image_dir", type=PATH, help=f"{IMAGES}, nerfstudio only {IMAGES_DEFAULT}."
)
@click.option("--overwrite", is_flag=True, help="Replace existing output files.")
@friendly_errors
def export(out, fmt, output, model, image_dir, overwrite):
    """Export the model OUT/sparse/MODEL for other tools."""
    from groupmatch.export import export as run

    path = run(out, fmt, output, model=model, image_dir=image_dir, overwrite=overwrite)
    click.echo(f"{fmt} written to {path}")


PICTURE_HELP = "Picture to write: .png, .jpg, .webp, .tif or .bmp."


@click.group()
def viz():
    """Pictures of a run: matches of a pair, groups, track lengths."""


def _check_output(output: Path) -> None:
    """Refuse an ``-o`` that cannot take the picture before drawing it: no picture format, or
    a path that cannot take a file (``write_picture`` makes missing folders)."""
    from groupmatch.io import check_output_file
    from groupmatch.viz import check_picture_path

    check_output_file(output, "-o", make_parents=True)
    check_picture_path(output)


def _save(image, output: Path) -> None:
    from groupmatch.viz import write_picture

    click.echo(f"written {write_picture(output, image)}")


@viz.command("matches")
@click.argument("out", type=PATH)
@click.argument("name0")
@click.argument("name1")
@click.option("-o", "--output", type=PATH, default=Path("matches.png"), help=PICTURE_HELP)
@click.option("--images", "image_dir", type=PATH, help=IMAGES_HELP)
@click.option("--seed", type=int, default=0, help="F-RANSAC seed (no DB).")
@click.option(
    "--max-width", type=click.IntRange(min=200), default=1600, help="Width of the picture, at most."
)
@click.option("--color", is_flag=True, help="Draw the photos in colour (default grey).")
@friendly_errors
def viz_matches(out, name0, name1, output, image_dir, seed, max_width, color):
    """The matches of NAME0 and NAME1, inliers coloured by score, outliers in red."""
    from groupmatch.viz import matches_figure

    _check_output(output)
    fig, stats = matches_figure(
        out, name0, name1, image_dir, seed=seed, max_width=max_width, gray=not color
    )
    click.echo(
        f"{plural(stats['matches'], 'match', 'matches')}, "
        f"{plural(stats['inliers'], 'inlier')} ({stats['source']})"
    )
    _save(fig, output)


@viz.command("groups")
@click.argument("out", type=PATH)
@click.option("-o", "--output", type=PATH, default=Path("groups.png"), help=PICTURE_HELP)
@click.option(
    "--size",
    type=click.IntRange(min=100),
    default=560,
    help="Side of the matrix and of the graph, in pixels.",
)
@friendly_errors
def viz_groups(out, output, size):
    """The overlap matrix in group order beside the co-visibility graph."""
    from groupmatch.viz import groups_figure

    _check_output(output)
    fig, stats = groups_figure(out, size)
    click.echo(
        f"{plural(stats['images'], 'image')}, {plural(stats['groups'], 'group')}, "
        f"{plural(stats['edges'], 'edge')}"
    )
    _save(fig, output)


@viz.command("tracks")
@click.argument("out", type=PATH)
@click.argument("name")
@click.option("-o", "--output", type=PATH, default=Path("tracks.png"), help=PICTURE_HELP)
@click.option("--images", "image_dir", type=PATH, help=IMAGES_HELP)
@click.option(
    "--source",
    type=click.Choice(["auto", "model", "group"]),
    default="auto",
    help="model: 3D points of sparse/MODEL; group: intra-group tracks of tracks.h5.",
)
@click.option("--model", type=click.IntRange(min=0), default=0, help=MODEL_HELP)
@friendly_errors
def viz_tracks(out, name, output, image_dir, source, model):
    """NAME's keypoints coloured by the number of images of their track."""
    from groupmatch.viz import tracks_figure

    _check_output(output)
    fig, stats = tracks_figure(out, name, image_dir, source=source, model=model)
    click.echo(
        f"{stats['tracked']} of {plural(stats['keypoints'], 'keypoint')} in tracks, "
        f"mean length {stats['mean_length']:.2f}"
    )
    _save(fig, output)


@click.command()
@click.argument("out", type=PATH)
@click.option("--images", "image_dir", type=PATH, help=IMAGES_HELP)
@friendly_errors
def report(out, image_dir):
    """(Re)write OUT/report.html and its pictures in OUT/report/."""
    from groupmatch.report import write_report

    click.echo(f"written {write_report(out, image_dir)}")
