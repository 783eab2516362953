import pytest

from groupmatch.config import Config, diff_configs, load_config
from groupmatch.errors import GroupmatchError


def test_defaults_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "features:\n  type: sift\n  max_keypoints: 1000\nverification:\n  max_error: 2\n"
    )
    config = load_config(path, {"features": {"max_keypoints": 500}, "seed": 3})
    assert config.features.type == "sift"
    assert config.features.max_keypoints == 500
    assert config.verification.max_error == 2.0 and isinstance(config.verification.max_error, float)
    assert config.seed == 3
    assert Config().features.type == "disk"  # defaults are not mutated


def test_unknown_key_lists_valid_keys(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("features:\n  kind: sift\n")
    with pytest.raises(GroupmatchError, match=r"unknown key features.'kind'; valid keys: type, "):
        load_config(path)
    path.write_text("featurs: {}\n")
    with pytest.raises(GroupmatchError, match="valid keys: features, pairs, grouping"):
        load_config(path)


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "features:\n  max_keypoints: many\n",
            "features.max_keypoints must be int or null, got 'many'",
        ),
        ("features:\n  max_keypoints: true\n", "must be int or null, got True"),
        ("features:\n  type: orb\n", "features.type must be one of disk, sift, got 'orb'"),
        ("features: 3\n", "features must be a mapping"),
        ("- a\n- b\n", "must be a mapping of sections"),
        ("features: [\n", "is not valid YAML (line 2, column 1): expected the node content"),
        (
            "verification: {max_error: 4e0}\n",
            "verification.max_error must be float, got '4e0' (YAML reads 4e0 as text: write it "
            "with a point, e.g. 1.0e-4)",
        ),
    ],
)
def test_bad_values(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(GroupmatchError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_config(path)


def test_missing_file():
    with pytest.raises(GroupmatchError, match="cannot read config"):
        load_config("/nonexistent/c.yaml")


def test_diff_configs_names_dotted_keys():
    a = Config().to_dict()
    b = load_config(None, {"features": {"type": "sift"}, "seed": 1}).to_dict()
    assert diff_configs(a, b) == ["features.type", "seed"]


def test_shipped_presets_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    presets = {
        p.stem: load_config(p) for p in root.glob("*.yaml") if not p.stem.startswith("train")
    }
    assert {"default", "fast", "pairwise-lightglue"} <= set(presets)
    assert presets["default"].to_dict() == Config().to_dict()  # the file spells out the defaults
    assert presets["fast"].matcher.type == "nn" and presets["fast"].features.type == "sift"
    assert presets["pairwise-lightglue"].matcher.type == "lightglue"


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"grouping": {"theta_min": 0.8, "theta_max": 0.2}}, "theta_min must be below"),
        ({"grouping": {"theta_min": float("nan")}}, "grouping.theta_min must be a finite number"),
        ({"grouping": {"max_size": 0}}, "grouping.max_size must be at least 1, got 0"),
        ({"features": {"max_keypoints": -5}}, "features.max_keypoints must be at least 1"),
        ({"pairs": {"min_overlap": 1.5}}, "pairs.min_overlap must be in [0, 1]"),
        ({"pairs": {"mode": "file"}}, "pairs.file must be set for mode file"),
        ({"verification": {"max_error": 0}}, "verification.max_error must be positive"),
        ({"mapping": {"num_threads": 0}}, "mapping.num_threads must be -1"),
        ({"executor": {"num_cpus": 0}}, "executor.num_cpus must be at least 1"),
        (
            {"camera": {"mode": "per_image", "model": "SIMPLE_PINHOLE", "params": "500,80,60"}},
            "camera.mode must be auto with a known camera",
        ),
    ],
)
def test_out_of_range_values(overrides, message):
    with pytest.raises(GroupmatchError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_config(None, overrides)


def _leaves(data: dict, prefix: str = "") -> set[str]:
    out = set()
    for key, value in data.items():
        if isinstance(value, dict):
            out |= _leaves(value, f"{prefix}{key}.")
        else:
            out.add(f"{prefix}{key}")
    return out


def test_every_setting_belongs_to_a_stage_or_changes_no_output():
    # a key no stage records would let a rerun keep files made with another value of it
    from groupmatch.pipeline import OUTPUT_FILES
    from groupmatch.stages import RESUMABLE_KEYS, STAGE_FILES, stage_settings

    config = Config().to_dict()  # CoMatcher: every stage takes part
    # the pass settings off (the default gates the passes at 0.1)
    config["matcher"] |= {"rematch_below": 0, "pass_min_overlap": 0.0, "pass_max_overlap": 1.0}
    recorded = set()
    passes = {"rematch_below": 30, "pass_min_overlap": 0.1, "pass_max_overlap": 0.5}
    rematching = {**config, "matcher": {**config["matcher"], **passes}}
    for variant in (config, rematching):  # the pass settings are recorded when they are on
        for mode in ("retrieval", "sequential"):  # pairs.window and loop_candidates: sequential's
            with_mode = {**variant, "pairs": {**variant["pairs"], "mode": mode}}
            for settings in stage_settings(with_mode).values():
                recorded |= _leaves(settings)
    assert _leaves(config) - recorded == RESUMABLE_KEYS
    # each pass setting redoes the matching stage, not connecting; off, the runs before it match
    off = stage_settings(config)
    for key, value in passes.items():
        on = stage_settings({**config, "matcher": {**config["matcher"], key: value}})
        assert on["matching"]["matcher"][key] == value and on["connecting"] == off["connecting"]
        assert key not in off["matching"]["matcher"]
    # ... and recorded only there: another window keeps a retrieval run's files
    other = {**config, "pairs": {**config["pairs"], "window": 3}}
    assert stage_settings(other) == stage_settings(config)
    # --overwrite removes every stage's files
    assert {name for files in STAGE_FILES.values() for name in files} <= set(OUTPUT_FILES)
    assert "stages.json" in OUTPUT_FILES


def test_pass_options_leave_a_lightglue_run_alone(tmp_path):
    """A LightGlue run has no passes: a new pass default keeps its matches, and so does a
    record that holds them (runs recorded them until 2026-12-24); CoMatcher's are redone."""
    from groupmatch.stages import StageRecords, settings_changed, stage_settings

    lightglue = Config().to_dict()
    lightglue["matcher"]["type"] = "lightglue"
    old = {**lightglue, "matcher": {**lightglue["matcher"], "pass_max_overlap": 1.0}}
    recorded = {"matcher": {**stage_settings(old)["matching"]["matcher"], "pass_min_overlap": 0.1}}
    now = stage_settings(lightglue)["matching"]
    assert "pass_min_overlap" not in now["matcher"] and settings_changed(recorded, now) == []
    recorded["matcher"]["filter_threshold"] = 0.2  # what LightGlue reads still counts
    assert settings_changed(recorded, now) == ["matcher.filter_threshold"]

    comatcher = Config().to_dict()
    before = stage_settings(
        {**comatcher, "matcher": {**comatcher["matcher"], "pass_max_overlap": 1.0}}
    )
    records = StageRecords(tmp_path)
    records.records["matching"] = {"settings": before["matching"], "done": True, "files": []}
    reason = records.stale("matching", stage_settings(comatcher)["matching"])
    assert reason == "settings changed (matcher.pass_max_overlap)"


def test_the_comatcher_file_is_recorded_by_content(tmp_path):
    from groupmatch.config import COMATCHER_WEIGHTS, WEIGHTS_DIR
    from groupmatch.stages import file_digest, stage_settings

    shipped = file_digest(WEIGHTS_DIR / COMATCHER_WEIGHTS)
    assert shipped is not None
    assert stage_settings(Config().to_dict())["matching"]["matcher"]["weights_sha1"] == shipped
    untrained = load_config(None, {"matcher": {"weights": "untrained"}}).to_dict()
    assert "weights_sha1" not in stage_settings(untrained)["matching"]["matcher"]
    path = tmp_path / "w.pt"
    path.write_bytes(b"first")
    config = load_config(None, {"matcher": {"weights": str(path)}}).to_dict()
    first = stage_settings(config)
    path.write_bytes(b"retrained")  # the same path, another file: its matches are redone
    second = stage_settings(config)
    assert second["matching"] != first["matching"] and second["connecting"] == first["connecting"]


def test_stage_records_keep_each_stage_peak_memory(tmp_path):
    import mmap
    import sys

    import numpy as np

    from groupmatch.stages import StageRecords

    if not sys.platform.startswith("linux"):
        pytest.skip("the per-stage peak needs /proc/self/clear_refs")

    def touch(megabytes: int) -> None:
        # new pages from the kernel: a malloc in a long-lived test worker may reuse pages that
        # are resident already, and then the peak does not move
        with mmap.mmap(-1, megabytes << 20) as block:
            np.frombuffer(block, dtype=np.uint8)[:] = 1

    records, timings, memory = StageRecords(tmp_path), {}, {}
    with records.run("features", {"x": 1}, timings, memory):
        touch(400)
    with records.run("overlap", {"x": 1}, timings, memory):
        touch(8)
    assert memory["features"] >= memory["overlap"] + 350  # the peak was reset between stages
    assert set(timings) == set(memory) == {"features", "overlap"}


def test_stage_records_hold_cpu_time_apart_from_wall_time(tmp_path):
    import time

    from groupmatch.stages import StageRecords

    records, timings, cpu = StageRecords(tmp_path), {}, {}
    with records.run("features", {"x": 1}, timings, None, cpu):
        end = time.process_time() + 0.3
        while time.process_time() < end:  # busy: CPU time as long as the wall time
            pass
    with records.run("overlap", {"x": 1}, timings, None, cpu):
        time.sleep(0.3)  # waiting, as for a host that takes the CPU away: wall time only
    assert timings["features"] >= 0.3 and cpu["features"] >= 0.3
    assert timings["overlap"] >= 0.3 and cpu["overlap"] < 0.1
    # a rerun that finds the stage done keeps the times of the run that computed it
    again = {}
    with records.run("features", {"x": 1}, None, None, again):
        pass
    assert again["features"] == cpu["features"]
    # a stage left unfinished by a version that kept no CPU time: the time it holds has none,
    # so its total is unknown when it finishes
    old = records.records["overlap"]
    old["done"] = False
    del old["cpu_seconds"]
    with records.run("overlap", {"x": 1}, None, None, again):
        pass
    assert again["overlap"] is None and old["seconds"] >= 0.3


def test_a_config_given_to_the_wrong_command_is_said_so(tmp_path):
    from groupmatch.config import TRAINING_SECTIONS
    from groupmatch.training.config import default_config as training_defaults
    from groupmatch.training.config import load_config as load_training_config

    assert tuple(training_defaults) == TRAINING_SECTIONS
    training, pipeline = tmp_path / "t.yaml", tmp_path / "p.yaml"
    training.write_text("data: {root: x}\noptim: {lr: 1.0e-4}\n")
    pipeline.write_text("features: {type: sift}\nseed: 3\n")
    for load, path, message in [
        (load_config, training, "is a training config (data, optim): pass it to groupmatch "
         "train --config, or give reconstruct a pipeline config (configs/default.yaml)"),
        (load_training_config, pipeline, "is a pipeline config (features, seed): pass it to "
         "groupmatch reconstruct --config, or give train a training config "
         "(configs/train_comatcher_real.yaml)"),
    ]:  # fmt: skip
        with pytest.raises(GroupmatchError) as err:
            load(path)
        assert str(err.value) == f"{path} {message}"
    # a mix of both is a typo in one of them, named as before
    pipeline.write_text("features: {type: sift}\noptim: {lr: 1.0e-4}\n")
    with pytest.raises(GroupmatchError, match="Unknown sections in .*: features"):
        load_training_config(pipeline)
