"""occjax.bootstrap: frame-resampled intervals against hand-computed and enumerated cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from occjax import bootstrap


def _all_resamples(num_frames: int) -> np.ndarray:
    """Every ordered draw of F frames from F with replacement, as (F**F, F) multiplicities."""
    draws = itertools.product(range(num_frames), repeat=num_frames)
    return np.array([np.bincount(d, minlength=num_frames) for d in draws])


def test_frame_multiplicities_sum_to_the_frames_and_are_seeded():
    a = bootstrap.resample_counts(7, 50, seed=3)
    assert a.shape == (50, 7) and (a.sum(1) == 7).all()
    np.testing.assert_array_equal(a, bootstrap.resample_counts(7, 50, seed=3))
    assert not np.array_equal(a, bootstrap.resample_counts(7, 50, seed=4))


def test_interval_of_a_hand_computed_case():
    # 4 frames of one object each, frame "b" wrong: a resample's accuracy is 1 - k/4 with k the
    # draws of "b", k ~ Binomial(4, 1/4): P(k=4) = 1/256, P(k>=3) = 13/256 = 0.051, P(k=0) =
    # 81/256. The 2.5 % quantile is the smallest accuracy whose CDF reaches 0.025: 0.25 (the
    # CDF of 0 is 0.004); the 97.5 % quantile is 1 (the CDF of 0.75 is 175/256 = 0.68).
    correct, labels, frames = np.array([1.0, 0, 1, 1]), np.zeros(4, int), ["a", "b", "c", "d"]
    index, f = bootstrap.frame_index(frames)
    exact = bootstrap.resampled_statistics(correct, labels, index, _all_resamples(f), 1)
    assert bootstrap.percentile_interval(exact["overall"]) == [0.25, 1.0]
    # the seeded random bootstrap gives the same (the quantiles are far from the CDF's steps)
    ci = bootstrap.accuracy_ci95(correct, labels, frames, 1, resamples=4000, seed=0)
    assert ci["overall"] == [0.25, 1.0] and ci["mean_class"] == [0.25, 1.0]
    assert ci == bootstrap.accuracy_ci95(correct, labels, frames, 1, resamples=4000, seed=0)


def test_frames_are_resampled_whole_against_brute_force():
    # 4 frames of several objects and 2 classes: each enumerated resample's statistics computed
    # directly from its concatenated objects
    frames = np.array(["f0", "f0", "f0", "f1", "f2", "f2", "f3", "f3", "f3", "f3"])
    labels = np.array([0, 0, 1, 1, 0, 1, 0, 0, 0, 1])
    correct = np.array([1, 0, 1, 0, 1, 1, 1, 1, 0, 0], float)
    index, f = bootstrap.frame_index(frames)
    counts = _all_resamples(f)
    got = bootstrap.resampled_statistics(correct, labels, index, counts, 2)
    for r, mult in enumerate(counts):
        take = np.concatenate([np.flatnonzero(index == j) for j in range(f)
                               for _ in range(mult[j])])
        c, y = correct[take], labels[take]
        assert got["overall"][r] == pytest.approx(c.mean())
        per_class = [c[y == k].mean() for k in (0, 1) if (y == k).any()]
        assert got["mean_class"][r] == pytest.approx(np.mean(per_class))
    # the interval is the (ceil(q R))-th smallest value (inverted CDF)
    vals = np.sort(got["overall"])
    lo, hi = bootstrap.percentile_interval(got["overall"])
    assert lo == vals[math.ceil(0.025 * vals.size) - 1]
    assert hi == vals[math.ceil(0.975 * vals.size) - 1]


def test_paired_difference_and_verdict():
    # B right wherever A is, and also on every object of frames "c" and "d": B - A > 0 in every
    # resample drawing "c" or "d"; P(neither) = (1/2)**4 = 0.0625 > 0.025, so the interval
    # starts at 0 and B is NOT shown better
    frames = ["a", "b", "c", "d"]
    a = np.array([1.0, 1, 0, 0])
    b = np.array([1.0, 1, 1, 1])
    labels = np.zeros(4, int)
    out = bootstrap.paired_difference_ci95(a, b, labels, frames, 1, resamples=4000)
    assert out["overall"]["diff"] == pytest.approx(0.5)
    assert out["overall"]["ci95"][0] == 0.0 and not out["overall"]["excludes_zero"]
    assert bootstrap.verdict("A", "B", out, "overall") == "no difference shown"
    # with 8 frames where B wins on 6: P(no winning frame drawn) = (1/4)**8, the interval > 0
    a8, b8 = np.array([1.0, 1, 0, 0, 0, 0, 0, 0]), np.ones(8)
    out8 = bootstrap.paired_difference_ci95(a8, b8, np.zeros(8, int), list("abcdefgh"), 1,
                                            resamples=4000)
    assert out8["overall"]["ci95"][0] > 0 and out8["overall"]["excludes_zero"]
    assert bootstrap.verdict("A", "B", out8, "overall") == "B beats A"
    assert bootstrap.verdict("B", "A", bootstrap.paired_difference_ci95(
        b8, a8, np.zeros(8, int), list("abcdefgh"), 1, resamples=4000), "overall") == "B beats A"


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="frames for"):
        bootstrap.accuracy_ci95(np.ones(3), np.zeros(3, int), ["a"], 1)
    empty = bootstrap.accuracy_ci95(np.ones(0), np.zeros(0, int), [], 1)
    assert empty["overall"] == [None, None]
