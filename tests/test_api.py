"""The Python API mirrors the CLI: same stage functions, a typed reconstruct."""

import inspect

import h5py
import pytest

import groupmatch


def test_api_names_resolve_to_the_stage_functions():
    from groupmatch import features, pipeline, retrieval

    assert groupmatch.reconstruct is pipeline.reconstruct
    assert groupmatch.extract_features is features.extract
    assert groupmatch.estimate_overlap is retrieval.run
    for name in groupmatch.__all__:
        obj = getattr(groupmatch, name)
        assert obj.__doc__, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        groupmatch.nope  # noqa: B018


def test_reconstruct_signature_is_typed():
    sig = inspect.signature(groupmatch.reconstruct)
    assert list(sig.parameters) == ["image_dir", "out_dir", "config", "overwrite", "progress"]
    assert sig.return_annotation in (dict, "dict")


def test_pairs_file_and_image_list(tmp_path, synth_scene):
    names = ["000.png", "001.png", "002.png", "003.png"]
    (tmp_path / "list.txt").write_text("\n".join(names) + "\n")
    (tmp_path / "pairs.txt").write_text("000.png 001.png\n001.png 002.png\n002.png 003.png\n")
    config = groupmatch.load_config(
        None,
        {
            "features": {"type": "sift", "max_keypoints": 1024},
            "matcher": {"type": "nn"},
            "image_list": str(tmp_path / "list.txt"),
            "pairs": {"mode": "file", "file": str(tmp_path / "pairs.txt")},
        },
    )
    summary = groupmatch.reconstruct(
        synth_scene / "images", tmp_path / "out", config, progress=False
    )
    assert summary["total"] == 4 and summary["pairs"] == 3
    assert (tmp_path / "out" / "pairs.txt").read_text() == (tmp_path / "pairs.txt").read_text()
    assert "reconstruct" in (tmp_path / "out" / "log.txt").read_text()
    # another pairs file, then another image list: the stages that depend on them are redone
    (tmp_path / "pairs.txt").write_text("000.png 001.png\n001.png 002.png\n")
    summary = groupmatch.reconstruct(
        synth_scene / "images", tmp_path / "out", config, progress=False
    )
    log = (tmp_path / "out" / "log.txt").read_text()
    assert "settings changed (pairs_file_sha1): redoing overlap, matching, verification" in log
    assert summary["pairs"] == 2
    (tmp_path / "list.txt").write_text("\n".join(names[:3]) + "\n")
    summary = groupmatch.reconstruct(
        synth_scene / "images", tmp_path / "out", config, progress=False
    )
    log = (tmp_path / "out" / "log.txt").read_text()
    assert "the images changed: redoing overlap, matching, verification, mapping" in log
    assert summary["total"] == 3 and summary["pairs"] == 2


def test_pairs_file_with_unknown_image(tmp_path, synth_scene):
    (tmp_path / "pairs.txt").write_text("000.png nope.png\n")
    config = groupmatch.load_config(
        None,
        {
            "features": {"type": "sift", "max_keypoints": 256},
            "matcher": {"type": "nn"},
            "image_list": None,
            "pairs": {"mode": "file", "file": str(tmp_path / "pairs.txt")},
        },
    )
    with pytest.raises(groupmatch.GroupmatchError, match="names 'nope.png'"):
        groupmatch.reconstruct(synth_scene / "images", tmp_path / "out", config, progress=False)


def test_a_run_started_from_another_runs_features_extracts_nothing(tmp_path):
    from groupmatch.errors import GroupmatchError
    from groupmatch.io import read_features
    from groupmatch.pipeline import extract_into, start_from_features

    scene = groupmatch.synthesize(tmp_path / "scene", num_images=5, seed=3, size=(200, 150))
    conf = {"features": {"type": "sift", "max_keypoints": 256}, "matcher": {"type": "nn"}}
    config = groupmatch.load_config(None, conf)
    extract_into(scene / "images", tmp_path / "a", config, progress=False)
    source = tmp_path / "a" / "features.h5"
    # features changed on purpose: a re-extraction would not give these back
    with h5py.File(source, "r+") as fd:
        fd["000.png/keypoints"][0] = [1.5, 2.5]
    start_from_features(tmp_path / "b", source, config)
    summary = groupmatch.reconstruct(scene / "images", tmp_path / "b", config, progress=False)
    assert summary["registered"] >= 4
    kpts = read_features(tmp_path / "b" / "features.h5", "000.png")["keypoints"]
    assert kpts[0].tolist() == [1.5, 2.5]
    with pytest.raises(
        GroupmatchError, match=r"b/config.yaml exists: start from features in a new"
    ):
        start_from_features(tmp_path / "b", source, config)
