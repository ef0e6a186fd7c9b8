"""Temporal decoding of dense per-snippet class probabilities.

The localizers label every snippet of a target video independently, so their predictions flicker
(the paper names this high-frequency noise as its main weakness). These pure functions turn the
`(N, K)` class probabilities of ONE video, in time order, into `(N,)` labels that change rarely:

- `viterbi_decode`: the label sequence maximising sum_t log p_t(y_t) - switch_penalty * #switches.
- `median_filter_probs`: a running median of each class's probability track, then argmax.
- `segment_decode`: every label exactly once, as one contiguous run, in the best order: the
  structure of a target video that performs each of the demo's steps once (the reacher's tasks).
- `decode`: picks one of them (or plain argmax) from primitive options, with the optional
  "none of the above" rule (`none_threshold`) applied consistently (see `with_none_column`).

"None of the above" evaluation: `none_counts`, `none_threshold_sweep` (pooled precision/recall/F1
per threshold; `none_sweep_totals` + `sweep_rows` for sums over processes), `best_none_threshold`,
`best_switch_penalty` (choices made on validation pairs), `HoldOutClassDataset`.

Inputs may be numpy arrays or torch tensors; the labels come back as the same kind (torch: int64 on
the input's device). The label -1 means "none of the above".
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

from lfo.errors import LfoInputError
from lfo.metrics import NONE_LABEL, snippet_accuracy, snippet_miou

DECODING_METHODS = ("argmax", "viterbi", "median", "segments")
# log(0) would make a class unreachable for Viterbi; clip probabilities to this floor first
_PROB_FLOOR = 1e-12


def _as_numpy(probs) -> np.ndarray:
    if isinstance(probs, torch.Tensor):
        probs = probs.detach().float().cpu().numpy()
    probs = np.asarray(probs, dtype=np.float64)
    if probs.ndim != 2:
        raise ValueError(f"decoding expects (N, K) class probabilities of one video, got shape {probs.shape}")
    return probs


def _like_input(labels: np.ndarray, like):
    if isinstance(like, torch.Tensor):
        return torch.as_tensor(labels, dtype=torch.long, device=like.device)
    return labels.astype(np.int64)


def with_none_column(probs: np.ndarray, none_threshold: float | None) -> np.ndarray:
    """Append a "none of the above" column holding the constant `none_threshold`.

    With plain argmax this is exactly the paper's rule (none when every class probability is below
    the threshold); with Viterbi or the median filter "none" becomes one more state that is smoothed
    like the others. Index K of the result stands for label -1.
    """
    if none_threshold is None:
        return probs
    if not 0.0 < none_threshold < 1.0:
        raise ValueError(f"none_threshold must lie in (0, 1) or be None, got {none_threshold}")
    none_column = np.full((probs.shape[0], 1), float(none_threshold))
    return np.concatenate([probs, none_column], axis=1)


def viterbi_decode(probs, switch_penalty: float):
    """Most likely label sequence under log-prob emissions and a constant penalty per label change.

    `probs`: (N, K) probabilities (rows need not sum to 1). `switch_penalty` >= 0 is in log units:
    a switch is kept only if it gains more than `switch_penalty` of log-likelihood, so an isolated
    flipped snippet disappears while a long segment of the other label survives.
    """
    scores = np.log(np.clip(_as_numpy(probs), _PROB_FLOOR, None))
    if switch_penalty < 0:
        raise ValueError(f"switch_penalty must be >= 0, got {switch_penalty}")
    n_steps, n_states = scores.shape
    if n_steps == 0:
        return _like_input(np.zeros(0, dtype=np.int64), probs)
    best = scores[0].copy()
    came_from = np.zeros((n_steps, n_states), dtype=np.int64)
    for t in range(1, n_steps):
        # either stay in the same label, or switch from the best label so far and pay the penalty
        best_prev = int(np.argmax(best))
        switch_score = best[best_prev] - switch_penalty
        stay = best >= switch_score
        came_from[t] = np.where(stay, np.arange(n_states), best_prev)
        best = np.where(stay, best, switch_score) + scores[t]
    labels = np.zeros(n_steps, dtype=np.int64)
    labels[-1] = int(np.argmax(best))
    for t in range(n_steps - 1, 0, -1):
        labels[t - 1] = came_from[t, labels[t]]
    return _like_input(labels, probs)


def check_smoothing_settings(switch_penalty, median_window, auto: str | None = None) -> None:
    """Refuse, naming the config key, a switch penalty or median window the decodings cannot use,
    before any training (``auto``: the word that lets the module choose the penalty itself)."""
    if not (switch_penalty == auto and auto is not None) and not (
        isinstance(switch_penalty, (int, float)) and not isinstance(switch_penalty, bool) and switch_penalty >= 0
    ):
        allowed = f" or {auto!r}" if auto is not None else ""
        raise LfoInputError(f"model.switch_penalty must be a number >= 0{allowed}, got {switch_penalty!r}")
    if isinstance(median_window, bool) or not isinstance(median_window, int) or not _is_median_window(median_window):
        raise LfoInputError(f"model.median_window must be a positive odd number of snippets, got {median_window!r}")


def _is_median_window(window: int) -> bool:
    return window >= 1 and window % 2 == 1


def median_filter_probs(probs, window: int):
    """Running median (odd `window`, edges padded by repetition) of each class track, then argmax."""
    values = _as_numpy(probs)
    if not _is_median_window(window):
        raise ValueError(f"median window must be a positive odd number of snippets, got {window}")
    half = window // 2
    padded = np.pad(values, ((half, half), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)  # (N, K, window)
    smoothed = np.median(windows, axis=-1)
    return _like_input(np.argmax(smoothed, axis=1), probs)


def segment_decode(probs):
    """The labelling of most log-likelihood in which each of the K labels occupies exactly one
    contiguous run (K runs, any order). Exact: for each of the K! orders, a dynamic programme over
    the K - 1 boundaries (O(K · N) with running maxima). Needs N >= K snippets."""
    values = _as_numpy(probs)
    n_steps, n_labels = values.shape
    if n_steps < n_labels:
        raise ValueError(f"segment decoding needs at least one snippet per label: {n_steps} snippets, {n_labels} labels")
    if n_labels > 6:
        raise ValueError(f"segment decoding tries every order of the labels; {n_labels} labels are too many (at most 6)")
    # cumulative[t, k]: log-likelihood of label k on snippets [0, t)
    cumulative = np.vstack([np.zeros(n_labels), np.cumsum(np.log(np.clip(values, _PROB_FLOOR, None)), axis=0)])
    best_score, best_labels = -np.inf, None
    for order in itertools.permutations(range(n_labels)):
        # score[t]: runs order[0..j] covering snippets [0, t), each run non-empty
        score = cumulative[:, order[0]].copy()
        score[0] = -np.inf
        starts = []  # per later run: its best start for each end t
        for label in order[1:]:
            opened = score - cumulative[:, label]  # run of `label` starting at s, after score[s]
            best_start = np.zeros(n_steps + 1, dtype=np.int64)
            running = np.full(n_steps + 1, -np.inf)
            for t in range(1, n_steps + 1):  # the run covers [start, t) with start <= t - 1
                previous = running[t - 1] if t > 1 else -np.inf
                if opened[t - 1] > previous:
                    running[t], best_start[t] = opened[t - 1], t - 1
                else:
                    running[t], best_start[t] = previous, best_start[t - 1]
            score = running + cumulative[:, label]
            score[0] = -np.inf
            starts.append(best_start)
        if score[n_steps] > best_score:
            best_score = score[n_steps]
            labels, end = np.empty(n_steps, dtype=np.int64), n_steps
            for label, best_start in zip(reversed(order[1:]), reversed(starts)):
                start = best_start[end]
                labels[start:end] = label
                end = start
            labels[:end] = order[0]
            best_labels = labels
    return _like_input(best_labels, probs)


def decode(
    probs,
    method: str = "argmax",
    switch_penalty: float = 2.0,
    median_window: int = 5,
    none_threshold: float | None = None,
):
    """Labels `(N,)` for the `(N, K)` probabilities of one video; -1 = none of the above."""
    if method not in DECODING_METHODS:
        raise ValueError(f"decoding method must be one of {DECODING_METHODS}, got {method!r}")
    if method == "segments":
        # "none" cannot be one more run: runs of the K labels first, then the paper's rule on top
        values = _as_numpy(probs)
        # a class of probability 0 on every snippet (one the demo lacks: MetaLocalizer.localize) is
        # no answer, so it gets no run; the other decodings never pick it either
        shown = np.flatnonzero((values > 0).any(axis=0))
        if shown.size == 0:  # no snippets, or nothing above 0: every class
            shown = np.arange(values.shape[1])
        labels = shown[np.asarray(segment_decode(values[:, shown]), dtype=np.int64)]
        if none_threshold is not None:
            labels = np.where(values.max(axis=1) < none_threshold, NONE_LABEL, labels)
        return _like_input(labels, probs)
    values = with_none_column(_as_numpy(probs), none_threshold)
    if method == "viterbi":
        labels = viterbi_decode(values, switch_penalty)
    elif method == "median":
        labels = median_filter_probs(values, median_window)
    else:
        labels = np.argmax(values, axis=1) if len(values) else np.zeros(0, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    if none_threshold is not None:
        n_classes = values.shape[1] - 1
        labels = np.where(labels == n_classes, NONE_LABEL, labels)
    return _like_input(labels, probs)


# ----------------------------------------------------------------------------------------------
# "None of the above": how well label -1 finds the target snippets of goals the demo never shows


def none_counts(pred, target) -> np.ndarray:
    """[true positives, false positives, false negatives] of the label -1 over one pair's snippets."""
    pred = np.asarray(pred.cpu() if isinstance(pred, torch.Tensor) else pred)
    target = np.asarray(target.cpu() if isinstance(target, torch.Tensor) else target)
    if pred.shape != target.shape:
        raise ValueError(f"pred and target differ in shape: {pred.shape} != {target.shape}")
    is_pred, is_true = pred == NONE_LABEL, target == NONE_LABEL
    return np.array([(is_pred & is_true).sum(), (is_pred & ~is_true).sum(), (~is_pred & is_true).sum()], dtype=np.int64)


def precision_recall(tp: int, fp: int, fn: int) -> tuple[float, float]:
    """Precision and recall; nan where undefined (nothing predicted / nothing to find)."""
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    return float(precision), float(recall)


def none_f1(precision: float, recall: float) -> float:
    """F1 of "none" from its precision and recall; 0 where either is undefined or zero."""
    if not precision > 0 or not recall > 0:  # also False for nan
        return 0.0
    return float(2 * precision * recall / (precision + recall))


SWEEP_TOTALS = ("tp", "fp", "fn", "miou_sum", "acc_sum")


def none_sweep_totals(pairs, thresholds, method: str = "argmax", **decode_options) -> np.ndarray:
    """`(len(thresholds), 5)` sums over `pairs` per threshold: "none" true/false positives, false
    negatives, and the sums of the pairs' snippet mIoU and accuracy (columns `SWEEP_TOTALS`).
    Sums, so that the shares of several processes add up before `sweep_rows`."""
    totals = np.zeros((len(thresholds), len(SWEEP_TOTALS)), dtype=np.float64)
    for row, threshold in enumerate(thresholds):
        for probs, target in pairs:
            pred = np.asarray(decode(_as_numpy(probs), method, none_threshold=threshold, **decode_options))
            target = np.asarray(target)
            totals[row, :3] += none_counts(pred, target)
            totals[row, 3] += snippet_miou(pred, target)
            totals[row, 4] += snippet_accuracy(pred, target)
    return totals


def sweep_rows(thresholds, totals: np.ndarray, n_pairs: int) -> list[dict]:
    """One row per threshold from `none_sweep_totals` (summed over `n_pairs` pairs)."""
    if n_pairs < 1:
        raise ValueError("a none-threshold sweep needs at least one (probs, target) pair")
    rows = []
    for threshold, (tp, fp, fn, miou_sum, acc_sum) in zip(thresholds, totals):
        precision, recall = precision_recall(int(tp), int(fp), int(fn))
        rows.append(
            {
                "threshold": float(threshold),
                "none_precision": precision,
                "none_recall": recall,
                "none_f1": none_f1(precision, recall),
                "miou": float(miou_sum / n_pairs),
                "acc": float(acc_sum / n_pairs),
            }
        )
    return rows


def none_threshold_sweep(pairs, thresholds, method: str = "argmax", **decode_options) -> list[dict]:
    """One row per threshold: "none" precision/recall/F1 pooled over the snippets of all `pairs`,
    and the mean snippet mIoU and accuracy over the pairs.

    `pairs`: iterable of `(probs (N, K), target labels (N,))`, target -1 where the snippet shows a
    goal the demo does not. Choose the threshold on validation pairs, never on a test set.
    """
    pairs = list(pairs)
    if not pairs:
        raise ValueError("none_threshold_sweep needs at least one (probs, target) pair")
    return sweep_rows(thresholds, none_sweep_totals(pairs, thresholds, method, **decode_options), len(pairs))


def best_none_threshold(rows: list[dict]) -> float:
    """The threshold of highest snippet mIoU on the sweep's episodes, "none" counted as a class
    (ties: highest "none" F1, then the lowest threshold). Not "none" F1 alone: with an unsure
    localizer, F1 is best when nearly every snippet is "none" (recall 1 at the base-rate
    precision), which wipes out the real segments (measured, docs/results.md)."""
    if not rows:
        raise ValueError("best_none_threshold needs the rows of a non-empty sweep")
    best = max(rows, key=lambda row: (row["miou"], row["none_f1"], -row["threshold"]))
    return best["threshold"]


def _mean_decoded_miou(pairs: list, method: str, **decode_options) -> float:
    """Mean snippet mIoU over `pairs` ((probs, target) of validation episodes) decoded with `method`."""
    if not pairs:
        raise ValueError("choosing a decoding setting needs at least one (probs, target) pair")
    return float(np.mean([snippet_miou(np.asarray(decode(_as_numpy(probs), method, **decode_options)), target)
                          for probs, target in pairs]))


def best_switch_penalty(pairs, penalties, none_threshold: float | None = None) -> tuple[float, list[dict]]:
    """The Viterbi switch penalty of highest mean snippet mIoU over `pairs` ((probs, target) of
    validation episodes; ties: the lowest penalty), and one row per penalty."""
    pairs = list(pairs)
    rows = [{"switch_penalty": float(penalty),
             "miou_smoothed": _mean_decoded_miou(pairs, "viterbi", switch_penalty=float(penalty), none_threshold=none_threshold)}
            for penalty in penalties]
    best = max(rows, key=lambda row: (row["miou_smoothed"], -row["switch_penalty"]))
    return best["switch_penalty"], rows


def best_decoding(pairs, methods, switch_penalty: float, median_window: int = 5,
                  none_threshold: float | None = None) -> tuple[str, list[dict]]:
    """The decoding of highest mean snippet mIoU over `pairs` ((probs, target) of validation
    episodes; ties: the earlier in `methods`), and one row per method."""
    pairs = list(pairs)
    rows = [{"decoding": method,
             "miou_smoothed": _mean_decoded_miou(pairs, method, switch_penalty=switch_penalty,
                                                 median_window=median_window, none_threshold=none_threshold)}
            for method in methods]
    best = max(enumerate(rows), key=lambda item: (item[1]["miou_smoothed"], -item[0]))[1]
    return best["decoding"], rows


def stored_decoding(module, setting: str) -> str:
    """The temporal decoding a loaded localizer names in its hyper-parameters, for use outside its
    test run. "auto" is chosen on validation episodes when the module is tested and is not stored
    in the checkpoint, so it is refused; the message names `setting`, where one can be named."""
    decoding = module.hparams.get("decoding", "argmax")
    if decoding == "auto":
        raise LfoInputError(
            f"{setting}: the checkpoint's decoding is 'auto', which is chosen on validation episodes when the "
            f"checkpoint is tested and is not stored in it (the test logs test/decoding_chosen_<name>); "
            f"name one of {DECODING_METHODS} instead"
        )
    return decoding


def hold_out_class(episode: dict, held_out: int) -> dict:
    """An episode whose demo never shows local class `held_out`: its demo snippets are removed and
    its target snippets labelled -1, so "none of the above" has something to find.

    Works on the unbatched episode dicts of `lfo.data.episodes.make_episode` (any preset); the
    network keeps `n_way` outputs and `MetaLocalizer` never predicts a class the demo lacks.
    """
    if not 0 <= held_out < int(episode["n_way"]):
        raise ValueError(f"held_out must be a local label in [0, {episode['n_way']}), got {held_out}")
    keep = episode["support_y"] != held_out
    if not bool(keep.any()):
        raise ValueError("holding this class out leaves the demo empty")
    out = dict(episode)
    out["support_x"], out["support_y"] = episode["support_x"][keep], episode["support_y"][keep]
    if "support_video" in out:
        # the demo is no longer its whole video: nothing may reuse work cached per video for it
        out["support_video"] = -1
    query_y = episode["query_y"].clone()
    query_y[query_y == held_out] = NONE_LABEL
    out["query_y"] = query_y
    return out


class HoldOutClassDataset(torch.utils.data.Dataset):
    """Episodes of `episodes` (e.g. an `EvaluationDataset`) with one class held out of each demo
    (`hold_out_class`): local label `index % n_way`, so every class is held out equally often and
    the result does not depend on any random state. Collate with `collate_episodes` as usual."""

    def __init__(self, episodes: torch.utils.data.Dataset):
        self.episodes = episodes

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, index: int) -> dict:
        episode = self.episodes[index]
        return hold_out_class(episode, held_out=index % int(episode["n_way"]))
