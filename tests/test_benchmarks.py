"""The benchmark scripts' own bookkeeping (their tables are run by hand, never in tests)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

from groupmatch.config import load_config, save_config
from groupmatch.stages import StageRecords, stage_settings

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    """A benchmark script as a module; its folder on the path, as when it runs (the scripts
    import each other)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def kept_run(work: Path, method: str, config, row: dict) -> None:
    """A finished run's folder as the pipeline leaves it (stage records, its features) and
    the benchmark's row of it."""
    out = work / method
    out.mkdir(parents=True)
    save_config(config, out / "config.yaml")
    (out / "features.h5").write_bytes(b"features")
    records = StageRecords(out)
    for stage, settings in stage_settings(config.to_dict()).items():
        if settings is not None:
            records.records[stage] = {"settings": settings, "done": True, "files": []}
    records.save()
    (work / f"{method}.json").write_text(json.dumps(row))


def test_bench_collections_runs_again_a_row_the_new_defaults_outdate(tmp_path, capsys):
    """A kept row counts while a rerun of its run would redo nothing (the pipeline's stage
    records): a run made before the defaults changed is set aside (run and row, nothing
    deleted) and its features are offered to the new run when their settings are the same."""
    kept_row = load_script("bench_collections").kept_row

    def config(**matcher):
        return load_config(None, {"features": {"max_keypoints": 1024}, "matcher": matcher})

    assert kept_row(tmp_path, "default", config()) == (None, None)  # nothing kept
    kept_run(tmp_path, "default", config(), {"wall": 1.0})
    assert kept_row(tmp_path, "default", config()) == ({"wall": 1.0}, None)

    model = str(tmp_path / "variant" / "sparse" / "0")
    kept_run(tmp_path, "variant", config(pass_max_overlap=1.0), {"wall": 2.0, "model": model})
    row, features = kept_row(tmp_path, "variant", config())
    assert row is None
    assert features == tmp_path / "variant.old1" / "features.h5"
    assert json.loads((tmp_path / "variant.old1.json").read_text()) == {
        "wall": 2.0,
        "model": str(tmp_path / "variant.old1" / "sparse" / "0"),  # the model moved with it
    }
    assert not (tmp_path / "variant").exists() and not (tmp_path / "variant.json").exists()
    assert capsys.readouterr().err.strip() == (
        f"{tmp_path / 'variant'}: matching: settings changed (matcher.pass_max_overlap): "
        "set aside as variant.old1, run again"
    )
    more = load_config(None, {"features": {"max_keypoints": 2048}})
    kept_run(tmp_path, "variant", more, {"wall": 3.0})
    assert kept_row(tmp_path, "variant", config()) == (None, None)  # its features do not fit
    assert json.loads((tmp_path / "variant.old2.json").read_text()) == {"wall": 3.0}

    # LightGlue has no passes: its run from before the gate is kept
    kept_run(tmp_path, "lightglue", config(type="lightglue", pass_max_overlap=1.0), {"wall": 4.0})
    assert kept_row(tmp_path, "lightglue", config(type="lightglue")) == ({"wall": 4.0}, None)


def test_bench_collections_maps_again_a_database_made_again(tmp_path, capsys):
    """A ``-global`` row maps a kept run's database: it is kept until that database is newer."""
    kept_global_row = load_script("bench_collections").kept_global_row
    (tmp_path / "default").mkdir()
    database = tmp_path / "default" / "database.db"
    database.write_bytes(b"db")
    row = tmp_path / "default-global.json"
    row.write_text(json.dumps({"wall": 5.0}))
    os.utime(database, (1000, 1000))
    os.utime(row, (2000, 2000))
    assert kept_global_row(tmp_path, "default-global") == {"wall": 5.0}
    os.utime(database, (3000, 3000))  # the default was run again
    assert kept_global_row(tmp_path, "default-global") is None
    assert json.loads((tmp_path / "default-global.old1.json").read_text()) == {"wall": 5.0}
    assert capsys.readouterr().err.strip() == (
        f"{tmp_path / 'default-global'}: {database} is newer: set aside as default-global.old1, "
        "run again"
    )


def test_pick_candidate_chooses_over_a_run_and_its_continuation(tmp_path, capsys):
    """Each run's pick (``curves.pick_step``: trained steps only, so a continuation's step 0,
    the first run's last file validated again, never counts twice), then the best score."""
    pick = load_script("pick_candidate").main

    def run(name: str, scores: dict[int, float]) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        records = [
            {"step": s, "val": {"real": {"auc@5": v}, "score": v}} for s, v in scores.items()
        ]
        (folder / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        for step in scores:
            (folder / f"comatcher_mv_step{step:05d}.pt").write_bytes(b"weights")
        return folder

    first = run("v5", {0: 47.15, 200: 46.2, 3000: 47.6})
    more = run("v5-long", {0: 47.6, 100: 47.4, 200: 47.9})
    assert pick([first]) == first / "comatcher_mv_step03000.pt"
    assert pick([first, more]) == more / "comatcher_mv_step00200.pt"
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"{more} step 200: the best score (no look-alike pairs in the log), score 47.90"
    )
    lower = run("v5-lower", {0: 47.6, 100: 47.0, 200: 47.6})  # a tie goes to the first run
    assert pick([first, lower]) == first / "comatcher_mv_step03000.pt"


def test_match_precision_fails_when_a_method_has_no_run(tmp_path):
    """A method asked for with no run keeps its row ("no run") and ends the script with a
    one-line error and exit 1, so an evaluation step that needed the row is not recorded done."""
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / "bench_match_precision.py"), "--work", str(tmp_path),
         "--scenes", "fountain-P11", "--methods", "disk_lightglue", "mine"],
        capture_output=True, text=True,
    )  # fmt: skip
    run = tmp_path / "runs" / "fountain-P11"
    assert done.returncode == 1
    assert f"| fountain-P11 | mine | (no run in {run / 'mine'}) |" in done.stdout.splitlines()
    assert done.stderr.strip() == (
        f"error: no matches.h5 in {run / 'disk_lightglue'}, {run / 'mine'}: run "
        "bench_reconstruct.py for those scenes and methods first"
    )


def test_match_precision_counts_the_pass_pairs_of_any_run(tmp_path):
    """``--passes``: the pairs a CoMatcher pass matched (their context names sources) in any of
    the runs, as ``pairs.txt`` orders them; intra-group and pairwise pairs are left out."""
    import h5py
    import numpy as np

    from groupmatch.io import write_matches, write_pairs

    pass_pairs = load_script("bench_match_precision").pass_pairs
    m0, s0 = np.array([0, -1]), np.array([0.9, 0.0])
    stored = {  # run: (source, target, context) as the pipeline writes them
        "one": [("a", "b", '{"group": ["a", "c"]}'), ("c", "d", '{"sources": ["c"]}')],
        "two": [("b", "c", None), ("d", "a", '{"sources": ["d", "b"], "target": "a"}')],
    }
    for name, rows in stored.items():
        run = tmp_path / name
        run.mkdir()
        write_pairs(run / "pairs.txt", [("a", "b"), ("c", "d"), ("b", "c"), ("a", "d")])
        with h5py.File(run / "matches.h5", "w") as fd:
            for source, target, context in rows:
                write_matches(fd, source, target, m0, s0, context)
    assert pass_pairs([tmp_path / "one"]) == {("c", "d")}
    assert pass_pairs([tmp_path / "one", tmp_path / "two"]) == {("c", "d"), ("a", "d")}


def test_pair_kinds_combines_two_runs_pass_matches():
    """``--pass-sets``: "shared" keeps the default's matches LightGlue has too (with the
    default's scores); "added" appends LightGlue's whose two keypoints the default leaves free,
    so the result stays one-to-one. ``--drop``: a share of the matches left out at random."""
    import numpy as np
    import pytest

    kinds = load_script("bench_pair_kinds")
    ours = (np.array([[0, 0], [1, 2], [3, 3]]), np.array([0.9, 0.5, 0.2], np.float32))
    theirs = (
        np.array([[0, 0], [1, 1], [2, 2], [4, 5]]),
        np.array([0.8, 0.7, 0.6, 0.3], np.float32),
    )
    idx, scores = kinds.combined(ours, theirs, "shared")
    assert idx.tolist() == [[0, 0]] and scores.tolist() == [pytest.approx(0.9)]
    idx, scores = kinds.combined(ours, theirs, "added")  # (1, 1): 1 taken; (2, 2): 2 taken
    assert idx.tolist() == [[0, 0], [1, 2], [3, 3], [4, 5]]
    assert scores.tolist() == pytest.approx([0.9, 0.5, 0.2, 0.3])
    with pytest.raises(ValueError, match="unknown rule 'both'"):
        kinds.combined(ours, theirs, "both")
    idx, scores = kinds.dropped(*theirs, 0.5, np.random.default_rng(0))
    assert len(idx) == 2 and set(map(tuple, idx.tolist())) <= {(0, 0), (1, 1), (2, 2), (4, 5)}
    kept = {tuple(m): s for m, s in zip(theirs[0].tolist(), theirs[1].tolist(), strict=True)}
    assert [kept[tuple(m)] for m in idx.tolist()] == pytest.approx(scores.tolist())


def test_pair_kinds_rewrites_pairs_in_a_copy_keeping_their_context(tmp_path):
    """A rewritten run stores the given matches of a pair (whichever order the run stored it
    in) with the pair's context, leaves its other pairs and the run itself as they were."""
    import h5py
    import numpy as np

    from groupmatch.io import pair_contexts, read_matches, write_features, write_matches

    kinds = load_script("bench_pair_kinds")
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.yaml", "images.txt"):
        (run / name).write_text("")
    with h5py.File(run / "features.h5", "w") as fd:
        for name in "abc":
            write_features(fd, name, {"keypoints": np.zeros((4, 2)), "descriptors": np.zeros(
                (4, 8)), "scores": np.ones(4), "image_size": [8, 8]})  # fmt: skip
    context = '{"sources": ["b"], "target": "a"}'
    with h5py.File(run / "matches.h5", "w") as fd:
        write_matches(fd, "b", "a", np.array([1, -1, -1, -1]), np.array([0.9, 0, 0, 0]), context)
        write_matches(fd, "a", "c", np.array([0, 1, -1, -1]), np.array([0.8, 0.7, 0, 0]))
    (tmp_path / "tmp").mkdir()
    new = {("a", "b"): (np.array([[2, 3], [0, 1]]), np.array([0.6, 0.5], np.float32))}
    out = kinds.rewritten_run(run, new, tmp_path / "tmp")
    idx, scores = read_matches(out / "matches.h5", "a", "b")
    assert sorted(idx.tolist()) == [[0, 1], [2, 3]]
    assert pair_contexts(out / "matches.h5") == {"a/b": context, "a/c": None}
    assert read_matches(out / "matches.h5", "a", "c")[0].tolist() == [[0, 0], [1, 1]]
    assert read_matches(run / "matches.h5", "a", "b")[0].tolist() == [[1, 0]]  # untouched
