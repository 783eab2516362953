"""The command line: one-line errors with exit code 2, nothing of the user's overwritten."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from groupmatch_cli.main import main


def run(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def _last_line(result):
    lines = [line for line in result.output.splitlines() if line.strip()]
    return lines[-1]


def test_empty_image_folder(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "notes.txt").write_text("hello")
    result = run("reconstruct", tmp_path / "images", tmp_path / "out")
    assert result.exit_code == 2
    assert _last_line(result).startswith("error: no images found in")
    assert not (tmp_path / "out").exists()


def test_missing_image_folder(tmp_path):
    result = run("reconstruct", tmp_path / "nope", tmp_path / "out")
    assert result.exit_code == 2
    assert "does not exist" in _last_line(result)


@pytest.mark.parametrize("name", ["photo.jpg", "walk.MP4"])
def test_a_file_as_the_image_folder(tmp_path, name):
    """A video gets the way to its frames."""
    given = tmp_path / name
    given.write_bytes(b"not read")
    result = run("reconstruct", given, tmp_path / "out")
    assert result.exit_code == 2
    assert (
        _last_line(result)
        == {
            "photo.jpg": f"error: image folder {given} is a file: pass the folder that holds the "
            "photos",
            "walk.MP4": f"error: image folder {given} is a video: extract its frames into a folder "
            f"first (groupmatch frames {given} FRAMES), then reconstruct that folder with "
            "--pairs sequential",
        }[name]
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("content", [None, b"\n \n", b"\xff\xfe not text"])
def test_a_bad_image_list_is_one_line_before_any_stage(tmp_path, content):
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.png").write_bytes(b"never read")
    listing = tmp_path / "list.txt"
    if content is not None:
        listing.write_bytes(content)
    result = run("reconstruct", images, tmp_path / "out", "--image-list", listing)
    assert result.exit_code == 2
    fix = "pass a UTF-8 text file of image names, one a line, relative to the image folder"
    expected = {
        None: f"error: cannot read image list {listing}: No such file or directory: {fix}",
        b"\n \n": f"error: image list {listing} names no image: write one image name a line "
        "(relative to the image folder), or leave out --image-list to use every image",
    }
    if content in expected:
        assert _last_line(result) == expected[content]
    else:
        assert _last_line(result).startswith(f"error: cannot read image list {listing}: ")
        assert _last_line(result).endswith(fix)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "model, params, message",
    [
        ("PINHOLE", "1,2,3", "takes 4 finite numbers (fx, fy, cx, cy), got 3"),
        ("PINHOLE", "a,b,c,d", "is not a list of numbers"),
        ("NOPE", "1,2,3", "unknown camera model 'NOPE'"),
        ("PINHOLE", None, "--camera-model and --camera-params go together"),
    ],
)
def test_camera_string_errors(tmp_path, sample_fountain, model, params, message):
    args = ["reconstruct", sample_fountain / "images", tmp_path / "out", "--camera-model", model]
    if params is not None:
        args += ["--camera-params", params]
    result = run(*args)
    assert result.exit_code == 2
    assert message in _last_line(result)
    assert not (tmp_path / "out").exists()


def test_refuses_foreign_nonempty_output(tmp_path, sample_fountain):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    result = run(
        "reconstruct", sample_fountain / "images", out, "--features", "sift", "--matcher", "nn"
    )
    assert result.exit_code == 2
    assert "is not empty and is not a groupmatch output" in _last_line(result)
    assert (out / "precious.txt").read_text() == "keep me"


def test_refuses_output_inside_images(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.png").write_bytes(b"")
    result = run("reconstruct", images, images / "out")
    assert result.exit_code == 2
    assert "is inside the image folder" in _last_line(result)


def test_unknown_config_key(tmp_path, sample_fountain):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("matcher:\n  kind: nn\n")
    result = run("reconstruct", sample_fountain / "images", tmp_path / "out", "--config", cfg)
    assert result.exit_code == 2
    assert "unknown key matcher.'kind'; valid keys: type, ratio_test" in _last_line(result)


def test_group_command(tmp_path):
    overlap = np.array([[1, 0.5, 0.1, 0], [0.5, 1, 0.4, 0], [0.1, 0.4, 1, 0], [0, 0, 0, 1.0]])
    np.save(tmp_path / "o.npy", overlap)
    (tmp_path / "names.txt").write_text("a.jpg\nb.jpg\nc.jpg\nd.jpg\n")
    out = tmp_path / "g.json"
    result = run(
        "group", "--overlap", tmp_path / "o.npy", "--names", tmp_path / "names.txt", "-o", out
    )
    assert result.exit_code == 0, result.output
    groups = json.loads(out.read_text())["groups"]
    # b has the largest degree (2) and takes a (0.5); c sees b (0.4) but not a (0.1 is no edge)
    assert groups == [["b.jpg", "a.jpg"], ["c.jpg"], ["d.jpg"]]
    result = run(
        "group",
        "--overlap",
        tmp_path / "o.npy",
        "--names",
        tmp_path / "names.txt",
        "-o",
        out,
        "--any-covisible",
        "--overwrite",  # other groups than the file's
    )
    assert result.exit_code == 0, result.output
    # an edge to one member is enough: c joins with score 0.4
    assert json.loads(out.read_text())["groups"] == [["b.jpg", "a.jpg", "c.jpg"], ["d.jpg"]]


@pytest.mark.parametrize(
    "matrix, extra, message",
    [
        (np.ones((2, 3)), [], "square"),
        (np.array([[1, 2.0], [2.0, 1]]), [], "[0, 1]"),
        (np.array([[1, np.nan], [np.nan, 1]]), [], "NaN"),
        (np.array([[1, 0.9], [0.1, 1]]), [], "symmetric"),
        (np.eye(2), ["--theta-min", "0.8", "--theta-max", "0.2"], "theta_min"),
        (np.eye(2), ["--max-size", "0"], "max_size"),
    ],
)
def test_group_input_errors(tmp_path, matrix, extra, message):
    np.save(tmp_path / "o.npy", matrix)
    result = run("group", "--overlap", tmp_path / "o.npy", "-o", tmp_path / "g.json", *extra)
    assert result.exit_code == 2
    assert message in _last_line(result)
    assert _last_line(result).startswith("error: ")
    assert not (tmp_path / "g.json").exists()


def test_group_replaces_another_file_only_with_overwrite(tmp_path):
    """A rerun with the same result leaves the -o file; other groups, or a file that is not
    groups, are refused and kept until --overwrite."""
    o = tmp_path / "o.npy"
    np.save(o, np.array([[1, 0.5, 0.5], [0.5, 1, 0.5], [0.5, 0.5, 1]]))
    out = tmp_path / "g.json"
    assert run("group", "--overlap", o, "-o", out).exit_code == 0
    first = out.read_text()
    assert json.loads(first)["groups"] == [["0", "1", "2"]]
    assert run("group", "--overlap", o, "-o", out).exit_code == 0
    assert out.read_text() == first
    result = run("group", "--overlap", o, "-o", out, "--max-size", 2)
    assert result.exit_code == 2
    assert _last_line(result) == (
        f"error: {out} exists and holds something else (other groups, or not a groups file): "
        "pass --overwrite to replace it, or -o another file"
    )
    assert out.read_text() == first
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    assert run("group", "--overlap", o, "-o", notes).exit_code == 2
    assert notes.read_text() == "mine"
    result = run("group", "--overlap", o, "-o", out, "--max-size", 2, "--overwrite")
    assert result.exit_code == 0, result.output
    assert len(json.loads(out.read_text())["groups"]) == 2


def test_group_names_wrong_length(tmp_path):
    np.save(tmp_path / "o.npy", np.eye(3))
    (tmp_path / "names.txt").write_text("a\nb\n")
    result = run("group", "--overlap", tmp_path / "o.npy", "--names", tmp_path / "names.txt")
    assert result.exit_code == 2
    assert "names" in _last_line(result)


def test_sift_with_a_learned_matcher_is_refused_up_front(tmp_path, sample_fountain):
    result = run("reconstruct", sample_fountain / "images", tmp_path / "out", "--features", "sift")
    assert result.exit_code == 2
    assert "--matcher comatcher needs DISK features" in _last_line(result)
    assert not (tmp_path / "out").exists()


def _no_temporaries(folder):
    return not [p for p in folder.rglob("*") if ".tmp" in p.name]


@pytest.mark.parametrize(
    "output, message",
    [
        ("missing/dir/g.json", "the folder {tmp}/missing/dir does not exist: create it"),
        ("folder", "-o {tmp}/folder is a folder: give a file name in it"),
    ],
)
def test_group_output_that_cannot_take_the_file(tmp_path, output, message):
    np.save(tmp_path / "o.npy", np.eye(3))
    (tmp_path / "folder").mkdir()
    result = run("group", "--overlap", tmp_path / "o.npy", "-o", tmp_path / output)
    assert result.exit_code == 2
    assert _last_line(result).startswith("error: -o ")
    assert message.format(tmp=tmp_path) in _last_line(result)
    assert _no_temporaries(tmp_path) and not (tmp_path / "missing").exists()
    assert list((tmp_path / "folder").iterdir()) == []


@pytest.mark.parametrize("command", [["matches", "a.png", "b.png"], ["groups"], ["tracks", "a"]])
def test_viz_output_folder_is_refused_before_drawing(tmp_path, command):
    (tmp_path / "folder").mkdir()
    result = run("viz", command[0], tmp_path / "out", *command[1:], "-o", tmp_path / "folder")
    assert result.exit_code == 2
    assert f"error: -o {tmp_path / 'folder'} is a folder" in _last_line(result)
    assert _no_temporaries(tmp_path) and not (tmp_path / "folder.tmp").exists()


@pytest.mark.parametrize("command", [["matches", "a.png", "b.png"], ["groups"], ["tracks", "a"]])
@pytest.mark.parametrize("name, given", [("g.pdf", "a .pdf picture"), ("g", "a picture without")])
def test_viz_output_without_a_picture_format_is_refused_before_drawing(
    tmp_path, command, name, given
):
    """A PNG named g.pdf (what viz once wrote, whatever the suffix) opens nowhere."""
    result = run("viz", command[0], tmp_path / "out", *command[1:], "-o", tmp_path / name)
    assert result.exit_code == 2
    assert _last_line(result).startswith(f"error: -o {tmp_path / name}: cannot write {given}")
    assert _last_line(result).endswith("end the name in .png or .jpg (also .webp, .tif, .bmp)")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "content, kind",
    [
        ("complex", "complex numbers"),
        ("objects", "Python objects"),
        ("pickle", "Python objects"),
        ("strings", "<U1 values"),
    ],
)
def test_group_overlap_that_is_not_real_numbers(tmp_path, content, kind):
    import pickle

    path = tmp_path / "o.npy"
    if content == "complex":
        np.save(path, np.eye(2) * (1 + 1j))
    elif content == "objects":
        np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    elif content == "pickle":
        path.write_bytes(pickle.dumps([[1.0, 0.0], [0.0, 1.0]]))
    else:
        np.save(path, np.array(["a", "b"]))
    result = run("group", "--overlap", path, "-o", tmp_path / "g.json")
    assert result.exit_code == 2
    assert _last_line(result) == (
        f"error: overlap file {path} holds {kind}, not real numbers: save the N x N matrix as "
        "floats, np.save(path, m.astype(np.float32))"
    )
    assert "Warning" not in result.output and not (tmp_path / "g.json").exists()


@pytest.mark.parametrize(
    "model, params, message",
    [
        ("PINHOLE", "-920,920,512,341", "focal length fx = -920 must be positive"),
        ("PINHOLE", "0,0,512,341", "focal length fx = 0 must be positive"),
        ("PINHOLE", "920,920,1500,341", "principal point (1500, 341) lies outside the 1024x683"),
        ("SIMPLE_PINHOLE", "3,512,341", "focal length f = 3 is 0.00293 x the longest side"),
        ("OPENCV", "920,920,512,341,5,0,0,0", "k1 = 5 is beyond what COLMAP's mapper accepts"),
    ],
)
def test_camera_params_without_sense(tmp_path, sample_fountain, model, params, message):
    result = run(
        "reconstruct",
        sample_fountain / "images",
        tmp_path / "out",
        "--camera-model",
        model,
        f"--camera-params={params}",
    )
    assert result.exit_code == 2
    assert _last_line(result).startswith("error: --camera-params: ")
    assert message in _last_line(result)
    assert not (tmp_path / "out").exists()  # refused before any stage


@pytest.mark.parametrize("content", ["", "# a comment\n", "0000.jpg 0000.jpg\n"])
def test_pairs_file_without_a_pair(tmp_path, sample_fountain, content):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(content)
    result = run("reconstruct", sample_fountain / "images", tmp_path / "out", "--pairs-file", pairs)
    assert result.exit_code == 2
    assert _last_line(result) == (
        f"error: pairs file {pairs} holds no pair of two different images: list at least one "
        "'name0 name1' line"
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("matcher", ["comatcher", "lightglue"])
@pytest.mark.parametrize("weights", ["missing", "corrupt", "other"])
def test_weights_are_checked_before_any_stage(tmp_path, sample_fountain, matcher, weights):
    import torch

    path = tmp_path / "w.pt"
    if weights == "corrupt":
        path.write_bytes(b"garbage" * 10)
    elif weights == "other":
        torch.save({"x": torch.zeros(2)}, path)
    args = ["reconstruct", sample_fountain / "images", tmp_path / "out", "--matcher", matcher]
    result = run(*args, "--weights", path)
    assert result.exit_code == 2
    expected = {
        "missing": f"error: weights file {path} does not exist: check the path",
        "corrupt": f"error: weights file {path} cannot be read (UnpicklingError): replace it",
        "other": f"error: --weights {path}: ",
    }[weights]
    assert _last_line(result).startswith(expected)
    assert not (tmp_path / "out").exists()  # before the features, not after them


def test_a_missing_shipped_file_is_reported_before_any_stage(
    tmp_path, sample_fountain, monkeypatch
):
    import groupmatch.models.weights

    monkeypatch.setattr(groupmatch.models.weights, "WEIGHTS_DIR", tmp_path / "weights")
    result = run("reconstruct", sample_fountain / "images", tmp_path / "out")
    assert result.exit_code == 2
    missing = tmp_path / "weights" / "comatcher_disk.pt"
    assert _last_line(result) == (
        f"error: the shipped weights {missing} are missing: reinstall groupmatch, or pass --weights"
    )
    assert not (tmp_path / "out").exists()


def test_untrained_weights_with_lightglue(tmp_path, sample_fountain):
    out = tmp_path / "out"
    args = ["--matcher", "lightglue", "--weights", "untrained"]
    result = run("reconstruct", sample_fountain / "images", out, *args)
    assert result.exit_code == 2
    assert _last_line(result) == (
        "error: command line: matcher.weights must be a file with matcher.type lightglue "
        "('untrained' is for comatcher), got 'untrained'"
    )
    assert not out.exists()


@pytest.mark.parametrize(
    "flag, value, key", [("--min-overlap", 5, "pairs.min_overlap"), ("--top-k", 0, "pairs.top_k")]
)
def test_overlap_values_out_of_range(tmp_path, flag, value, key):
    (tmp_path / "out").mkdir()
    result = run("overlap", tmp_path / "out", flag, value)
    assert result.exit_code == 2
    assert _last_line(result).startswith(f"error: command line: {key} must be")
    assert list((tmp_path / "out").iterdir()) == []


def test_synth_into_a_file(tmp_path):
    path = tmp_path / "scene"
    path.write_text("mine")
    result = run("synth", path, "--images", 2, "--size", "64x48")
    assert result.exit_code == 2
    assert (
        _last_line(result)
        == f"error: {path} is a file: choose a folder (new or empty) for the scene"
    )
    assert path.read_text() == "mine"


def test_synth_never_touches_a_user_file(tmp_path):
    out = tmp_path / "userdir"
    (out / "images").mkdir(parents=True)
    (out / "images" / "123.png").write_bytes(b"my photo")
    (out / "images" / "000.png").write_bytes(b"my other photo")
    result = run("synth", out, "--images", 2, "--size", "64x48")
    assert result.exit_code == 2
    assert _last_line(result) == (
        f"error: {out} holds 2 file(s) that synth did not write, e.g. {out}/images/000.png: "
        "choose a new or empty folder (nothing was changed)"
    )
    assert sorted(p.name for p in out.rglob("*")) == ["000.png", "123.png", "images"]
    assert (out / "images" / "000.png").read_bytes() == b"my other photo"


def test_synth_reruns_into_its_own_folder_only(tmp_path):
    out = tmp_path / "scene"
    assert run("synth", out, "--images", 3, "--size", "64x48").exit_code == 0
    assert run("synth", out, "--images", 2, "--size", "64x48").exit_code == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == ["000.png", "001.png"]
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000.npy", "001.npy"]
    (out / "images" / "notes.txt").write_text("mine")  # a user file makes it theirs
    result = run("synth", out, "--images", 3, "--size", "64x48")
    assert result.exit_code == 2
    assert f"e.g. {out}/images/notes.txt" in _last_line(result)
    assert (out / "images" / "notes.txt").read_text() == "mine"
    assert not (out / "images" / "002.png").exists()


def _renamed_ground_truth(gt, out, rename):
    import pycolmap

    rec = pycolmap.Reconstruction(str(gt))
    for image in rec.images.values():
        image.name = rename(image.name)
    out.mkdir()
    rec.write_text(str(out))
    return out


def test_evaluate_without_common_images(tmp_path):
    from groupmatch.synthetic import synthesize

    scene = synthesize(tmp_path / "scene", 4, seed=1, size=(64, 48))
    other = _renamed_ground_truth(scene / "gt", tmp_path / "other", lambda n: "x" + n)
    for extra in ([], ["--json"]):
        result = run("evaluate", scene / "gt", "--gt", other, *extra)
        assert result.exit_code == 2
        assert _last_line(result) == (
            f"error: model {scene / 'gt'} and ground truth {other} share no image name (model: "
            "000.png, 001.png, ...; ground truth: x000.png, x001.png, ...): pass the ground "
            "truth of these images"
        )


def test_evaluate_json_is_strict_json(tmp_path):
    import json

    from groupmatch.synthetic import synthesize

    scene = synthesize(tmp_path / "scene", 2, seed=1, size=(64, 48))
    result = run("evaluate", scene / "gt", "--gt", scene / "gt", "--json")
    assert result.exit_code == 0, result.output

    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    metrics = json.loads(result.output, parse_constant=refuse)
    # two images cannot be aligned: the rotation and centre errors are undefined
    assert metrics["rot_err_median_deg"] is None and metrics["center_err_median"] is None
    assert metrics["registered"] == 2 and metrics["auc5"] > 99


@pytest.mark.parametrize(
    "matrix, names, message",
    [
        (np.ones((3, 3)), None, "a 3x3 overlap matrix for 11 images: pass --names"),
        (np.full((11, 11), 2.0), None, "overlap values must be in [0, 1]"),
        (np.triu(np.ones((11, 11))), None, "the overlap matrix is not symmetric"),
        (np.eye(11), [f"{k:04d}.jpg" for k in range(10)] + ["nope.jpg"], "lacks '0010.jpg'"),
        (np.eye(11), [f"{k:04d}.jpg" for k in range(10)], "10 image names for a 11x11 overlap"),
    ],
    ids=["size", "range", "asymmetric", "other-image", "too-few-names"],
)
def test_reconstruct_overlap_errors_before_any_stage(
    tmp_path, sample_fountain, matrix, names, message
):
    np.save(tmp_path / "o.npy", matrix)
    args = [
        "reconstruct",
        sample_fountain / "images",
        tmp_path / "out",
        "--overlap",
        tmp_path / "o.npy",
    ]
    if names is not None:
        (tmp_path / "names.txt").write_text("\n".join(names) + "\n")
        args += ["--names", tmp_path / "names.txt"]
    result = run(*args)
    assert result.exit_code == 2, result.output
    assert _last_line(result).startswith("error: ") and message in _last_line(result)
    assert not (tmp_path / "out").exists()  # checked before OUT is even made


def test_reconstruct_names_without_overlap(tmp_path, sample_fountain):
    (tmp_path / "names.txt").write_text("0000.png\n")
    result = run(
        "reconstruct",
        sample_fountain / "images",
        tmp_path / "out",
        "--names",
        tmp_path / "names.txt",
    )
    assert result.exit_code == 2
    assert (
        _last_line(result) == "error: --names lists the rows of --overlap: pass --overlap O.npy too"
    )


def test_group_prints_its_result_once_in_the_singular(tmp_path):
    """One image: "1 group of 1 image", on stdout only (not logged to stderr as well)."""
    np.save(tmp_path / "o.npy", np.zeros((1, 1)))
    out = tmp_path / "g.json"
    result = run("group", "--overlap", tmp_path / "o.npy", "-o", out)
    assert result.exit_code == 0, result.output
    assert result.stdout == f"1 group of 1 image; sizes (size:count) 1:1; written to {out}\n"
    assert result.stderr == ""


def test_group_slight_asymmetry_is_a_groupmatch_warning(tmp_path):
    """A slightly asymmetric matrix: one ``groupmatch: warning:`` line on stderr, no Python
    UserWarning with its source line."""
    import warnings

    o = tmp_path / "o.npy"
    np.save(o, np.array([[0, 0.5], [0.5005, 0]]))
    out = tmp_path / "g.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warnings.warn would fail the command
        result = run("group", "--overlap", o, "-o", out)
    assert result.exit_code == 0, result.output
    assert result.stderr == (
        f"groupmatch: warning: {o}: the overlap matrix is slightly asymmetric (max diff 0.0005); "
        "using (O + O.T) / 2\n"
    )
    assert "UserWarning" not in result.output
    assert result.stdout == f"1 group of 2 images; sizes (size:count) 2:1; written to {out}\n"


def test_counted_words():
    from groupmatch.text import of_total, plural

    assert plural(0, "image") == "0 images"
    assert plural(1, "image") == "1 image"
    assert plural(2, "pair") == "2 pairs"
    assert plural(1, "match", "matches") == "1 match"
    assert plural(3, "match", "matches") == "3 matches"
    assert of_total(1, 1, "image") == "1/1 image"
    assert of_total(1, 2, "image") == "1/2 images"


def test_reconstruct_line_counts_in_the_singular():
    from groupmatch.pipeline import matched_by

    summary = {"passes": 1, "intra_pairs": 3, "groups": 1, "pass_pairs": 2, "pairwise_pairs": 0}
    assert matched_by(summary) == "3 inside 1 group, 2 in 1 CoMatcher pass, 0 pairwise"
    summary.update(passes=2, groups=3)
    assert matched_by(summary) == "3 inside 3 groups, 2 in 2 CoMatcher passes, 0 pairwise"


def test_train_with_a_missing_init_file_stops_before_building_data(tmp_path):
    import yaml

    config = tmp_path / "train.yaml"
    missing = tmp_path / "v2.pt"
    config.write_text(
        yaml.safe_dump(
            {
                "data": {"root": str(tmp_path / "data")},
                "model": {"init": str(missing)},
                "train": {"out_dir": str(tmp_path / "run")},
            }
        )
    )
    result = run("train", "--config", config)
    assert result.exit_code == 2
    assert _last_line(result) == (
        f"error: model.init: {missing} does not exist: put the file to start from there "
        "(the config's header says how), or set model.init: null for zero gates"
    )
    assert not (tmp_path / "data").exists()  # checked before the (long) data build
