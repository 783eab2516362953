"""The groupwise stage's rematching of weak pass pairs (``matcher.rematch_below``)."""

import h5py
import numpy as np

from groupmatch.groupwise import REMATCHED, pass_pairs, rematch_weak_pairs
from groupmatch.io import atomic_h5, names_to_pair, read_matches, write_features, write_matches
from groupmatch.schedule import Pass, Schedule

SIZES = {"a": 10, "b": 11, "c": 30, "t": 31}  # keypoints per image: the stub tells them apart


def _matches0(n0: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Source keypoint i -> target keypoint i for the first k of n0."""
    m0 = np.full(n0, -1)
    m0[:k] = np.arange(k)
    return m0, np.where(m0 >= 0, 0.9, 0.0)


class CountingLightGlue:
    """A pairwise matcher that finds 8 matches for source a, 2 for b and 25 for c."""

    found = {10: 8, 11: 2, 30: 25}

    def __init__(self):
        self.pairs = 0

    def __call__(self, batch):
        self.pairs += len(batch)
        return [
            _matches0(len(f0["keypoints"]), self.found[len(f0["keypoints"])]) for f0, _ in batch
        ]


def _setup(tmp_path):
    rng = np.random.default_rng(0)
    features, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    with h5py.File(features, "w") as fd:
        for name, n in SIZES.items():
            write_features(
                fd,
                name,
                {
                    "keypoints": rng.uniform(0, 100, (n, 2)),
                    "descriptors": rng.normal(size=(n, 4)),
                    "scores": np.ones(n),
                    "image_size": np.array([100, 100]),
                },
            )
    with atomic_h5(matches) as fd:  # one CoMatcher pass: 3, 5 and 20 matches
        for name, k in (("a", 3), ("b", 5), ("c", 20)):
            write_matches(fd, name, "t", *_matches0(SIZES[name], k), context='{"pass": 1}')
    return features, matches


def test_weak_pass_pairs_take_lightglue_where_it_finds_more_and_resume(tmp_path):
    features, matches = _setup(tmp_path)
    pairs = [("a", "t"), ("b", "t"), ("c", "t")]
    lightglue = CountingLightGlue()
    counts = rematch_weak_pairs(lightglue, features, matches, pairs, below=6, progress=False)
    # a (3) and b (5) are under 6; c (20) is not matched again
    assert lightglue.pairs == 2
    assert counts == {"rematched": 2, "rematch_replaced": 1}
    assert len(read_matches(matches, "a", "t")[0]) == 8  # LightGlue's 8 beat the pass's 3
    assert len(read_matches(matches, "b", "t")[0]) == 5  # the pass's 5 beat LightGlue's 2
    assert len(read_matches(matches, "c", "t")[0]) == 20
    with h5py.File(matches, "r") as fd:
        attrs = {s: dict(fd[names_to_pair(s, "t")].attrs) for s in "abc"}
    assert attrs["a"] == {"context": '{"pass": 1}', REMATCHED: "lightglue"}
    assert attrs["b"] == {"context": '{"pass": 1}', REMATCHED: "comatcher"}
    assert attrs["c"] == {"context": '{"pass": 1}'}
    assert not (tmp_path / "matches.rematch.h5").exists()
    # a second run checks nothing again (b is still weak, but was checked) and counts the same
    again = rematch_weak_pairs(lightglue, features, matches, pairs, below=6, progress=False)
    assert lightglue.pairs == 2 and again == counts


def test_rematching_is_off_at_zero(tmp_path):
    features, matches = _setup(tmp_path)
    lightglue = CountingLightGlue()
    counts = rematch_weak_pairs(lightglue, features, matches, [("a", "t")], below=0)
    assert counts == {"rematched": 0, "rematch_replaced": 0} and lightglue.pairs == 0
    assert len(read_matches(matches, "a", "t")[0]) == 3


def test_a_killed_runs_scratch_is_not_trusted_and_overwrite_removes_it(tmp_path):
    from groupmatch.pipeline import OUTPUT_FILES

    features, matches = _setup(tmp_path)
    scratch = tmp_path / "matches.rematch.h5"
    with atomic_h5(scratch) as fd:  # a killed run's LightGlue result for a/t, since changed
        write_matches(fd, "a", "t", *_matches0(SIZES["a"], 10))
    lightglue = CountingLightGlue()
    rematch_weak_pairs(lightglue, features, matches, [("a", "t")], below=6, progress=False)
    assert lightglue.pairs == 1  # matched again, not read from the old scratch
    assert len(read_matches(matches, "a", "t")[0]) == 8
    assert not scratch.exists()
    assert scratch.name in OUTPUT_FILES  # --overwrite clears one a kill left


def test_rematching_takes_the_pass_pairs_the_overlap_estimate_sees_as_covisible():
    names = ["a", "b", "c", "t", "u"]
    schedule = Schedule(
        intra={},
        passes=[
            Pass(group=0, sources=(0, 1, 2), target=3),
            Pass(group=0, sources=(0, 1), target=4),
        ],
        pairwise=[(2, 4)],
    )
    every = [("a", "t"), ("b", "t"), ("c", "t"), ("a", "u"), ("b", "u")]
    assert pass_pairs(schedule, names) == every
    covisible = np.zeros((5, 5))
    covisible[0, 3] = 0.2  # a-t one way
    covisible[4, 1] = 0.05  # u-b the other way
    covisible[2, 4] = 0.9  # c-u is pairwise, not a pass pair
    assert pass_pairs(schedule, names, covisible) == [("a", "t"), ("b", "u")]
