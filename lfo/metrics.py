"""Localization metrics: snippet mIoU and accuracy (the paper's), segment F1 and mAP (the temporal
action segmentation / localization literature's), and the evaluation protocol's aggregation.

All functions take 1-D integer label sequences of one (demo, target) pair, one entry per target
snippet in time order, as numpy arrays, torch tensors or lists. ``-1`` is "none of the above".

Protocol (REFERENCE §3): each metric is computed per pair, averaged over the pairs of one repeat,
then the mean and standard deviation (``np.std``, ddof 0) are taken over the repeats.
"""

from __future__ import annotations

from collections import defaultdict
from typing import NamedTuple, Sequence

import numpy as np

NONE_LABEL = -1
F1_THRESHOLDS = (0.1, 0.25, 0.5)
MAP_THRESHOLD = 0.5


def _as_labels(values, name: str) -> np.ndarray:
    if hasattr(values, "detach"):  # torch tensor, on any device
        values = values.detach().cpu().numpy()
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D sequence of labels, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{name}: expected integer labels, got dtype {array.dtype}")
    return array.astype(np.int64)


def _pair(pred, target) -> tuple[np.ndarray, np.ndarray]:
    pred, target = _as_labels(pred, "pred"), _as_labels(target, "target")
    if pred.shape != target.shape:
        raise ValueError(f"pred and target differ in length: {pred.shape[0]} != {target.shape[0]}")
    if pred.size == 0:
        raise ValueError("pred and target are empty: a target video needs at least one snippet")
    return pred, target


def snippet_miou(pred, target) -> float:
    """Mean over the labels present in ``pred`` or ``target`` of |pred=l and gt=l| / |pred=l or gt=l|.

    "None" (-1) is a label like any other, as in the original evaluation.
    """
    pred, target = _pair(pred, target)
    labels = np.union1d(pred, target)
    is_pred = pred[None, :] == labels[:, None]
    is_true = target[None, :] == labels[:, None]
    intersection = (is_pred & is_true).sum(axis=1)
    union = (is_pred | is_true).sum(axis=1)  # > 0 for every label in the union
    return float(np.mean(intersection / union))


def snippet_accuracy(pred, target) -> float:
    """Correct target snippets / all target snippets."""
    pred, target = _pair(pred, target)
    return float(np.mean(pred == target))


# ----------------------------------------------------------------------------------------------
# Segments


class Segment(NamedTuple):
    label: int
    start: int  # first snippet
    end: int  # one past the last snippet


def segments_from_labels(labels) -> list[Segment]:
    """Merge runs of equal consecutive labels into segments, in time order."""
    labels = _as_labels(labels, "labels")
    if labels.size == 0:
        return []
    boundaries = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [labels.size]])
    return [Segment(int(labels[s]), int(s), int(e)) for s, e in zip(starts, ends)]


def segment_iou(a: Segment, b: Segment) -> float:
    intersection = max(0, min(a.end, b.end) - max(a.start, b.start))
    union = (a.end - a.start) + (b.end - b.start) - intersection
    return intersection / union


def _foreground(segments: list[Segment], ignore_labels: Sequence[int]) -> list[Segment]:
    return [s for s in segments if s.label not in ignore_labels]


def segment_f1_counts(pred, target, tau: float, ignore_labels: Sequence[int] = (NONE_LABEL,)):
    """True positives, false positives and false negatives of the predicted segments at IoU ``tau``.

    The temporal-action-segmentation definition (Lea et al. 2017, as in MS-TCN): each predicted
    segment, in time order, is matched to the same-label ground-truth segment of highest IoU; it is
    a true positive if that IoU >= tau and the ground-truth segment is not matched yet, else a false
    positive. Unmatched ground-truth segments are false negatives. Segments of ``ignore_labels``
    ("none" by default: background in that literature) are left out on both sides.
    """
    pred, target = _pair(pred, target)
    predicted = _foreground(segments_from_labels(pred), ignore_labels)
    truth = _foreground(segments_from_labels(target), ignore_labels)
    matched = np.zeros(len(truth), dtype=bool)
    tp = fp = 0
    for segment in predicted:
        candidates = [(segment_iou(segment, g), j) for j, g in enumerate(truth) if g.label == segment.label]
        # ties go to the earliest ground-truth segment, as MS-TCN's argmax does
        best_iou, best_j = max(candidates, key=lambda candidate: candidate[0], default=(0.0, -1))
        if best_iou >= tau and not matched[best_j]:
            matched[best_j] = True
            tp += 1
        else:
            fp += 1
    return tp, fp, int((~matched).sum())


def f1_from_counts(tp: int, fp: int, fn: int) -> float:
    """2PR / (P + R); 0 when there is nothing to match or nothing matched."""
    if tp == 0:
        return 0.0
    precision, recall = tp / (tp + fp), tp / (tp + fn)
    return 2 * precision * recall / (precision + recall)


def segment_f1(pred, target, tau: float, ignore_labels: Sequence[int] = (NONE_LABEL,)) -> float:
    """F1@tau of one pair (see :func:`segment_f1_counts`)."""
    return f1_from_counts(*segment_f1_counts(pred, target, tau, ignore_labels))


def average_precision(scores: Sequence[float], is_tp: Sequence[bool], n_positives: int) -> float:
    """Area under the precision-recall curve with precision made monotone (VOC / ActivityNet style)."""
    if n_positives == 0:
        raise ValueError("average precision needs at least one ground-truth segment")
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    hits = np.asarray(is_tp, dtype=np.float64)[order]
    tp_cum, fp_cum = np.cumsum(hits), np.cumsum(1.0 - hits)
    recall = np.concatenate([[0.0], tp_cum / n_positives, [1.0]])
    precision = np.concatenate([[0.0], tp_cum / np.maximum(tp_cum + fp_cum, 1e-12), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[1:] != recall[:-1]) + 1
    return float(np.sum((recall[steps] - recall[steps - 1]) * precision[steps]))


def segment_map(pred, target, confidence, tau: float = MAP_THRESHOLD, ignore_labels: Sequence[int] = (NONE_LABEL,)) -> float:
    """Mean average precision of the merged predicted segments of one pair, at IoU ``tau``.

    Each predicted segment is a detection of its label, scored by the mean of ``confidence`` (the
    per-snippet max class probability) over its snippets. Per class, detections are ranked by
    score; each is a true positive if its best-IoU unmatched same-label ground-truth segment has
    IoU >= tau (that segment is then used up). AP per class as in :func:`average_precision`, then
    the mean over the classes with a ground-truth segment. Classes are an episode's own labels
    (a demo defines them), so ranking is within one pair; the protocol averages over pairs.
    Returns nan when the target has no segment outside ``ignore_labels``.
    """
    pred, target = _pair(pred, target)
    confidence = np.asarray(confidence.detach().cpu() if hasattr(confidence, "detach") else confidence, dtype=np.float64)
    if confidence.shape != pred.shape:
        raise ValueError(f"confidence: expected shape {pred.shape}, got {confidence.shape}")
    predicted = _foreground(segments_from_labels(pred), ignore_labels)
    truth = _foreground(segments_from_labels(target), ignore_labels)
    if not truth:
        return float("nan")
    precisions = []
    for label in sorted({g.label for g in truth}):
        gts = [g for g in truth if g.label == label]
        detections = [s for s in predicted if s.label == label]
        scores = [float(confidence[s.start : s.end].mean()) for s in detections]
        order = np.argsort(-np.asarray(scores), kind="stable")
        used = np.zeros(len(gts), dtype=bool)
        is_tp = []
        for k in order:
            ious = np.array([segment_iou(detections[k], g) for g in gts])
            ious[used] = -1.0
            best = int(np.argmax(ious))
            hit = bool(ious[best] >= tau)
            used[best] |= hit
            is_tp.append(hit)
        ranked_scores = [scores[k] for k in order]
        precisions.append(average_precision(ranked_scores, is_tp, len(gts)) if detections else 0.0)
    return float(np.mean(precisions))


# ----------------------------------------------------------------------------------------------
# Per pair and per protocol


def metric_key(name: str, tau: float) -> str:
    """``f1@10`` for F1 at IoU 0.1, ``map@50`` for mAP at 0.5 (the literature's naming)."""
    return f"{name}@{round(tau * 100)}"


def pair_metrics(pred, target, confidence=None) -> dict[str, float]:
    """Every metric of one (demo, target) pair: ``miou``, ``acc``, ``f1@10/25/50`` and, when the
    per-snippet confidence is given, ``map@50``."""
    metrics = {"miou": snippet_miou(pred, target), "acc": snippet_accuracy(pred, target)}
    for tau in F1_THRESHOLDS:
        metrics[metric_key("f1", tau)] = segment_f1(pred, target, tau)
    if confidence is not None:
        metrics[metric_key("map", MAP_THRESHOLD)] = segment_map(pred, target, confidence, MAP_THRESHOLD)
    return metrics


def raw_and_smoothed_metrics(pred, smoothed_pred, target, confidence=None) -> dict[str, float]:
    """:func:`pair_metrics` of a pair's per-snippet labels, and of its decoded ones (``lfo.decoding``)
    under the same keys with ``_smoothed`` appended: one record of the evaluation protocol."""
    record = pair_metrics(pred, target, confidence)
    record.update({f"{key}_smoothed": value for key, value in pair_metrics(smoothed_pred, target, confidence).items()})
    return record


def aggregate_repeats(values: Sequence[float], repeats: Sequence[int]) -> tuple[float, float]:
    """Mean over the pairs of each repeat (nan pairs left out), then mean and std over repeats."""
    values, repeats = np.asarray(values, dtype=np.float64), np.asarray(repeats)
    if values.shape != repeats.shape or values.size == 0:
        raise ValueError(f"expected as many repeat ids as values (> 0), got {repeats.shape} and {values.shape}")
    per_repeat = []
    for r in np.unique(repeats):
        v = values[(repeats == r) & ~np.isnan(values)]
        if v.size:
            per_repeat.append(v.mean())
    if not per_repeat:
        return float("nan"), float("nan")
    return float(np.mean(per_repeat)), float(np.std(per_repeat))


class ProtocolAggregator:
    """Collects per-pair metrics of one evaluation set and aggregates them by repeat.

    ``add(repeat, pair_metrics(...))`` for every pair, then ``compute()`` ->
    ``{name: (mean, std)}``. ``as_rows()`` / ``from_rows()`` turn the records into a float array
    and back, so that several processes can gather them before computing.
    """

    def __init__(self):
        self.repeats: list[int] = []
        self.records: dict[str, list[float]] = defaultdict(list)

    def __len__(self) -> int:
        return len(self.repeats)

    def add(self, repeat: int, metrics: dict[str, float]) -> None:
        if self.records and set(metrics) != set(self.records):
            raise ValueError(f"pair metrics {sorted(metrics)} differ from the earlier {sorted(self.records)}")
        self.repeats.append(int(repeat))
        for name, value in metrics.items():
            self.records[name].append(float(value))

    def names(self) -> list[str]:
        return sorted(self.records)

    def as_rows(self) -> np.ndarray:
        """``(n_pairs, 1 + n_metrics)`` float64: the repeat, then the metrics in ``names()`` order."""
        columns = [self.repeats] + [self.records[n] for n in self.names()]
        return np.asarray(columns, dtype=np.float64).reshape(len(columns), -1).T

    @classmethod
    def from_rows(cls, rows: np.ndarray, names: Sequence[str]) -> "ProtocolAggregator":
        aggregator = cls()
        for row in np.asarray(rows):
            aggregator.add(int(row[0]), dict(zip(names, row[1:])))
        return aggregator

    def compute(self) -> dict[str, tuple[float, float]]:
        if not self.repeats:
            return {}
        return {name: aggregate_repeats(values, self.repeats) for name, values in self.records.items()}
