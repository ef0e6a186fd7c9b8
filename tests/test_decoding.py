"""Temporal decoding: Viterbi with a switch penalty, median filter, "none of the above"."""

import numpy as np
import pytest
import torch

from lfo.decoding import (
    HoldOutClassDataset,
    decode,
    hold_out_class,
    median_filter_probs,
    none_counts,
    none_sweep_totals,
    none_threshold_sweep,
    precision_recall,
    segment_decode,
    sweep_rows,
    viterbi_decode,
)


def _probs_from_labels(labels, n_classes=2, confidence=0.8):
    """Soft probabilities whose argmax is `labels`."""
    labels = np.asarray(labels)
    probs = np.full((len(labels), n_classes), (1 - confidence) / (n_classes - 1))
    probs[np.arange(len(labels)), labels] = confidence
    return probs


# a long segment of 0, one flipped snippet, then a long true segment of 1
NOISY = [0] * 10 + [1] + [0] * 5 + [1] * 12
CLEAN = [0] * 16 + [1] * 12


def test_viterbi_removes_an_isolated_flip_and_keeps_a_long_segment():
    labels = viterbi_decode(_probs_from_labels(NOISY), switch_penalty=3.0)
    np.testing.assert_array_equal(labels, CLEAN)


def test_viterbi_without_penalty_is_argmax():
    probs = np.random.default_rng(0).dirichlet(np.ones(3), size=40)
    np.testing.assert_array_equal(viterbi_decode(probs, switch_penalty=0.0), probs.argmax(1))


def test_viterbi_huge_penalty_gives_one_label_the_best_overall():
    probs = _probs_from_labels([0] * 5 + [1] * 20)
    np.testing.assert_array_equal(viterbi_decode(probs, switch_penalty=1e6), np.ones(25))


def test_viterbi_finds_the_optimum_of_its_objective_by_brute_force():
    rng = np.random.default_rng(1)
    probs = rng.dirichlet(np.ones(3), size=7)
    penalty = 0.7

    def score(seq):
        return np.log(probs[np.arange(7), seq]).sum() - penalty * np.count_nonzero(np.diff(seq))

    grid = np.stack(np.meshgrid(*[np.arange(3)] * 7, indexing="ij"), -1).reshape(-1, 7)
    best = max(grid, key=score)
    assert score(viterbi_decode(probs, penalty)) == pytest.approx(score(best))


def _runs(labels):
    """Labels of the maximal runs, in order."""
    labels = np.asarray(labels)
    return labels[np.r_[True, labels[1:] != labels[:-1]]].tolist()


def test_segment_decoding_finds_its_optimum_by_brute_force():
    for seed in range(5):
        probs = np.random.default_rng(seed).dirichlet(np.ones(3), size=8)

        def score(seq):
            return np.log(probs[np.arange(8), seq]).sum()

        grid = np.stack(np.meshgrid(*[np.arange(3)] * 8, indexing="ij"), -1).reshape(-1, 8)
        feasible = [seq for seq in grid if sorted(_runs(seq)) == [0, 1, 2]]
        best = max(feasible, key=score)
        labels = segment_decode(probs)
        assert sorted(_runs(labels)) == [0, 1, 2]
        assert score(labels) == pytest.approx(score(best))


def test_segment_decoding_keeps_every_label_once_where_viterbi_drops_or_repeats_one():
    # label 1 has a long run, a flicker inside label 0's run, and label 2 only a weak short run
    noisy = _probs_from_labels([0] * 6 + [1] + [0] * 5 + [1] * 10 + [2] * 2 + [0] * 3, n_classes=3, confidence=0.6)
    labels = segment_decode(noisy)
    assert sorted(_runs(labels)) == [0, 1, 2]
    np.testing.assert_array_equal(labels[:12], 0)  # the flicker is gone
    assert len(_runs(viterbi_decode(noisy, switch_penalty=0.0))) > 3


def test_segments_give_no_run_to_a_class_the_demo_lacks():
    # MetaLocalizer.localize zeroes the column of a class the demo never shows
    probs = _probs_from_labels([0] * 5 + [1] * 5, n_classes=3, confidence=0.8)
    probs[:, 2] = 0.0
    labels = decode(probs, "segments")
    np.testing.assert_array_equal(labels, [0] * 5 + [1] * 5)
    # fewer snippets than classes, but enough for the shown ones
    assert decode(probs[[0, 9]], "segments").tolist() == [0, 1]


def test_segments_through_decode_with_none_and_in_torch():
    probs = _probs_from_labels(CLEAN)
    probs[3] = [0.3, 0.3]  # below the threshold
    labels = decode(torch.as_tensor(probs), "segments", none_threshold=0.5)
    assert isinstance(labels, torch.Tensor) and labels.dtype == torch.long
    expected = np.array(CLEAN)
    expected[3] = -1
    np.testing.assert_array_equal(labels.numpy(), expected)
    with pytest.raises(ValueError, match="at least one snippet per label"):
        segment_decode(np.full((2, 3), 1 / 3))


def test_median_filter_removes_an_isolated_flip_and_keeps_a_long_segment():
    np.testing.assert_array_equal(median_filter_probs(_probs_from_labels(NOISY), window=5), CLEAN)


def test_median_filter_rejects_even_windows():
    with pytest.raises(ValueError, match="odd"):
        median_filter_probs(_probs_from_labels(CLEAN), window=4)


def test_none_threshold_with_argmax_is_the_papers_rule():
    probs = np.array([[0.9, 0.1], [0.55, 0.45], [0.2, 0.8]])
    np.testing.assert_array_equal(decode(probs, "argmax", none_threshold=0.6), [0, -1, 1])


def test_viterbi_smooths_none_like_any_other_label():
    labels = [0] * 8 + [1] * 8
    probs = _probs_from_labels(labels, confidence=0.9)
    probs[12] = [0.5, 0.5]  # one uncertain snippet inside a confident segment
    assert decode(probs, "argmax", none_threshold=0.6)[12] == -1
    np.testing.assert_array_equal(decode(probs, "viterbi", switch_penalty=2.0, none_threshold=0.6), labels)


def test_tensors_in_tensors_out():
    probs = torch.tensor(_probs_from_labels(NOISY), dtype=torch.float32)
    for method in ("argmax", "viterbi", "median"):
        labels = decode(probs, method)
        assert isinstance(labels, torch.Tensor) and labels.dtype == torch.long and labels.shape == (len(NOISY),)


def test_bad_inputs_name_what_was_expected():
    with pytest.raises(ValueError, match=r"\(N, K\)"):
        decode(np.zeros(5))
    with pytest.raises(ValueError, match="method"):
        decode(np.zeros((3, 2)), "crf")
    with pytest.raises(ValueError, match="none_threshold"):
        decode(np.zeros((3, 2)), none_threshold=1.5)


# ----------------------------------------------------------------------------------------------
# "None of the above"


def test_none_counts_and_precision_recall():
    pred = np.array([-1, -1, 0, 1, -1, 0])
    target = np.array([-1, 0, -1, 1, -1, 0])
    tp, fp, fn = none_counts(pred, target)
    assert (tp, fp, fn) == (2, 1, 1)
    assert precision_recall(tp, fp, fn) == pytest.approx((2 / 3, 2 / 3))
    precision, recall = precision_recall(0, 0, 0)
    assert np.isnan(precision) and np.isnan(recall)


def test_threshold_sweep_finds_more_none_as_the_threshold_rises():
    # confident on the demo's goals, unsure on the snippets of the goal it never showed
    target = np.array([0] * 6 + [-1] * 4 + [1] * 6)
    probs = _probs_from_labels(np.where(target < 0, 0, target), confidence=0.9)
    probs[target < 0] = [0.55, 0.45]
    rows = none_threshold_sweep([(probs, target)], thresholds=[0.3, 0.6, 0.95])
    assert [r["threshold"] for r in rows] == [0.3, 0.6, 0.95]
    assert np.isnan(rows[0]["none_precision"]) and rows[0]["none_recall"] == 0.0
    assert rows[1]["none_precision"] == 1.0 and rows[1]["none_recall"] == 1.0 and rows[1]["miou"] == 1.0
    assert rows[2]["none_recall"] == 1.0 and rows[2]["none_precision"] == pytest.approx(4 / 16)


def test_sweep_totals_of_parts_add_up_to_the_sweep_of_the_whole():
    # what several processes do: sum their totals, then make the rows
    rng = np.random.default_rng(3)
    pairs = [(rng.dirichlet(np.ones(2), size=9), rng.integers(-1, 2, size=9)) for _ in range(5)]
    thresholds = [0.55, 0.7, 0.9]
    parts = none_sweep_totals(pairs[:2], thresholds) + none_sweep_totals(pairs[2:], thresholds)
    whole = none_threshold_sweep(pairs, thresholds)
    for from_parts, row in zip(sweep_rows(thresholds, parts, len(pairs)), whole):
        assert from_parts == pytest.approx(row, nan_ok=True)
        assert 0.0 <= row["none_f1"] <= 1.0


def test_hold_out_class_removes_it_from_the_demo_and_marks_it_none_in_the_target():
    episode = {
        "support_x": torch.arange(6.0)[:, None],
        "support_y": torch.tensor([0, 0, 1, 1, 2, 2]),
        "query_x": torch.arange(5.0)[:, None],
        "query_y": torch.tensor([2, 2, 0, 1, 1]),
        "n_way": 3,
        "support_video": 7,
        "query_video": 8,
    }
    held = hold_out_class(episode, held_out=2)
    assert held["support_y"].tolist() == [0, 0, 1, 1]
    # part of video 7 only: the classifier's per-video feature cache must not serve it
    assert (held["support_video"], held["query_video"]) == (-1, 8)
    assert held["support_x"][:, 0].tolist() == [0, 1, 2, 3]
    assert held["query_y"].tolist() == [-1, -1, 0, 1, 1]
    assert episode["query_y"].tolist() == [2, 2, 0, 1, 1]  # the input is left as it was
    with pytest.raises(ValueError, match="held_out"):
        hold_out_class(episode, held_out=3)


def test_hold_out_class_dataset_cycles_through_the_classes():
    episode = {
        "support_x": torch.zeros(4, 1),
        "support_y": torch.tensor([0, 0, 1, 1]),
        "query_x": torch.zeros(3, 1),
        "query_y": torch.tensor([0, 1, 1]),
        "n_way": 2,
    }
    dataset = HoldOutClassDataset([episode] * 3)
    assert len(dataset) == 3
    assert [dataset[i]["query_y"].tolist() for i in range(3)] == [[-1, 1, 1], [0, -1, -1], [-1, 1, 1]]
