"""Metric cases computed by hand."""

import math

import numpy as np
import pytest
import torch

from lfo.metrics import (
    ProtocolAggregator,
    Segment,
    aggregate_repeats,
    average_precision,
    f1_from_counts,
    pair_metrics,
    raw_and_smoothed_metrics,
    segment_f1,
    segment_f1_counts,
    segment_map,
    segments_from_labels,
    snippet_accuracy,
    snippet_miou,
)


def test_miou_perfect_and_disjoint():
    assert snippet_miou([0, 0, 1, 1], [0, 0, 1, 1]) == 1.0
    # label 0: pred {0,1}, gt {2,3} -> 0; label 1: pred {2,3}, gt {0,1} -> 0
    assert snippet_miou([0, 0, 1, 1], [1, 1, 0, 0]) == 0.0


def test_miou_hand_case():
    pred = [0, 0, 0, 1, 1, 1]
    gt = [0, 0, 1, 1, 1, 1]
    # label 0: |{0,1}| / |{0,1,2}| = 2/3 ; label 1: |{3,4,5}| / |{2,3,4,5}| = 3/4
    assert snippet_miou(pred, gt) == pytest.approx((2 / 3 + 3 / 4) / 2)


def test_miou_counts_labels_only_in_prediction_and_none():
    pred = [0, 0, 2, -1]
    gt = [0, 0, 1, 1]
    # labels {-1, 0, 1, 2}: IoU -1 = 0, 0 = 1, 1 = 0, 2 = 0 -> 1/4
    assert snippet_miou(pred, gt) == pytest.approx(0.25)
    # a correctly predicted "none" counts like any label
    assert snippet_miou([-1, -1, 0], [-1, 0, 0]) == pytest.approx((1 / 2 + 1 / 2) / 2)


def test_miou_accepts_tensors_and_rejects_bad_input():
    assert snippet_miou(torch.tensor([1, 1]), np.array([1, 0])) == pytest.approx((1 / 2 + 0) / 2)
    with pytest.raises(ValueError, match="differ in length"):
        snippet_miou([0, 1], [0])
    with pytest.raises(ValueError, match="empty"):
        snippet_miou([], [])
    with pytest.raises(ValueError, match="integer"):
        snippet_miou([0.5], [0.0])


def test_accuracy():
    assert snippet_accuracy([0, 1, 1, -1], [0, 1, 0, 0]) == 0.5


def test_segments_from_labels():
    assert segments_from_labels([0, 0, 1, 1, 1, 0, -1]) == [
        Segment(0, 0, 2),
        Segment(1, 2, 5),
        Segment(0, 5, 6),
        Segment(-1, 6, 7),
    ]
    assert segments_from_labels([]) == []


def test_f1_hand_case():
    gt = [0] * 10 + [1] * 10
    # predicted segments: 0 [0,4), 1 [4,6), 0 [6,10), 1 [10,20)
    pred = [0] * 4 + [1] * 2 + [0] * 4 + [1] * 10
    # IoUs: 0[0,4) vs gt0 = 0.4; 1[4,6) vs gt1 = 0; 0[6,10) vs gt0 = 0.4 (gt0 already used when
    # the first matched); 1[10,20) vs gt1 = 1
    assert segment_f1_counts(pred, gt, 0.1) == (2, 2, 0)  # P = 1/2, R = 1 -> F1 = 2/3
    assert segment_f1(pred, gt, 0.1) == pytest.approx(2 / 3)
    assert segment_f1_counts(pred, gt, 0.5) == (1, 3, 1)  # P = 1/4, R = 1/2 -> F1 = 1/3
    assert segment_f1(pred, gt, 0.5) == pytest.approx(1 / 3)
    assert segment_f1(gt, gt, 0.5) == 1.0


def test_f1_breaks_an_iou_tie_towards_the_earliest_ground_truth_segment():
    # pred's run of 0 on [2, 5) overlaps both runs of 0 in gt with IoU 0.2; the earlier one is
    # already matched, so (as in MS-TCN) it is a false positive, not a match of the later one
    gt = [0, 0, 0, 1, 0, 0, 0]
    pred = [0, 1, 0, 0, 0, 1, 1]
    assert segment_f1_counts(pred, gt, 0.1) == (1, 3, 2)


def test_f1_ignores_none_segments():
    gt = [0, 0, 0, 0, -1, -1, 1, 1]
    pred = [0, 0, 0, 0, 1, 1, 1, 1]
    # gt foreground: 0 [0,4), 1 [6,8); pred 1 [4,8) has IoU 2/4 with gt 1
    assert segment_f1_counts(pred, gt, 0.5) == (2, 0, 0)
    assert segment_f1_counts(pred, gt, 0.6) == (1, 1, 1)
    assert f1_from_counts(0, 0, 0) == 0.0


def test_average_precision_hand_case():
    # ranked hits: TP, FP, TP with 2 positives -> P = 1, 1/2, 2/3 at R = 1/2, 1/2, 1
    # monotone precision: 1 at R=1/2, 2/3 at R=1 -> AP = 1/2 * 1 + 1/2 * 2/3
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 2) == pytest.approx(0.5 + 1 / 3)
    assert average_precision([0.9], [False], 1) == 0.0


def test_segment_map_ranks_by_confidence():
    gt = [0] * 4 + [1] * 4
    pred = [0, 0, 0, 1, 1, 1, 1, 1]  # class 0: [0,3) IoU 3/4; class 1: [3,8) IoU 4/5
    assert segment_map(pred, gt, np.full(8, 0.9)) == 1.0
    # segments: 0 [0,2) IoU 1/2 (hit), 1 [2,3) IoU 0 (miss), 0 [3,4) IoU 1/4 (miss), 1 [4,8) IoU 1
    pred = [0, 0, 1, 0, 1, 1, 1, 1]
    conf = np.array([0.5, 0.5, 0.95, 0.9, 0.8, 0.8, 0.8, 0.8])
    # each class ranks its miss first (0.9 > 0.5, 0.95 > 0.8): FP then TP -> AP 1/2 for both
    assert segment_map(pred, gt, conf) == pytest.approx(0.5)
    # the hits more confident: TP then FP -> AP 1 for both
    conf = np.array([0.9, 0.9, 0.1, 0.1, 0.8, 0.8, 0.8, 0.8])
    assert segment_map(pred, gt, conf) == pytest.approx(1.0)
    assert math.isnan(segment_map([-1, -1], [-1, -1], [0.5, 0.5]))


def test_segment_map_missing_class_scores_zero():
    gt = [0, 0, 1, 1]
    pred = [0, 0, 0, 0]  # class 1 never predicted -> AP 0; class 0 [0,4) IoU 1/2 -> AP 1
    assert segment_map(pred, gt, np.ones(4)) == pytest.approx(0.5)


def test_pair_metrics_keys():
    metrics = pair_metrics([0, 0, 1], [0, 1, 1], confidence=[0.9, 0.8, 0.7])
    assert set(metrics) == {"miou", "acc", "f1@10", "f1@25", "f1@50", "map@50"}
    assert metrics["acc"] == pytest.approx(2 / 3)
    assert "map@50" not in pair_metrics([0], [0])


def test_raw_and_smoothed_metrics_keep_the_two_labellings_apart():
    target, confidence = [0, 0, 1, 1], [0.9, 0.8, 0.7, 0.6]
    record = raw_and_smoothed_metrics([0, 1, 0, 1], [0, 0, 1, 1], target, confidence)
    assert record["acc"] == 0.5 and record["acc_smoothed"] == 1.0
    assert {k: v for k, v in record.items() if not k.endswith("_smoothed")} == pair_metrics([0, 1, 0, 1], target, confidence)
    assert set(record) == {key for name in pair_metrics([0], [0], [1.0]) for key in (name, f"{name}_smoothed")}


def test_aggregate_repeats_mean_then_std():
    values = [1.0, 0.0, 0.5, 0.5, 0.2]
    repeats = [0, 0, 1, 1, 2]
    # per repeat: 0.5, 0.5, 0.2 -> mean 0.4, std sqrt(((0.1)^2 * 2 + 0.2^2) / 3)
    mean, std = aggregate_repeats(values, repeats)
    assert mean == pytest.approx(0.4)
    assert std == pytest.approx(math.sqrt((0.01 * 2 + 0.04) / 3))
    # nan pairs (e.g. mAP of a target without segments) are left out
    assert aggregate_repeats([1.0, float("nan")], [0, 0]) == (1.0, 0.0)


def test_protocol_aggregator_round_trip():
    agg = ProtocolAggregator()
    agg.add(0, {"miou": 1.0, "acc": 1.0})
    agg.add(1, {"miou": 0.5, "acc": 0.0})
    agg.add(1, {"miou": 0.0, "acc": 1.0})
    result = agg.compute()
    assert result["miou"] == pytest.approx((0.625, 0.375))
    assert result["acc"] == pytest.approx((0.75, 0.25))
    rebuilt = ProtocolAggregator.from_rows(agg.as_rows(), agg.names())
    assert {k: pytest.approx(v) for k, v in rebuilt.compute().items()} == result
    with pytest.raises(ValueError, match="differ"):
        agg.add(0, {"miou": 1.0})
