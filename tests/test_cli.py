"""The command line: one-line errors with exit code 2, nothing of the user's overwritten."""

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
    import json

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
