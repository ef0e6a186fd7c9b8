"""Temporal decoding of dense per-snippet class probabilities.

The localizers label every snippet of a target video independently, so their predictions flicker
(the paper names this high-frequency noise as its main weakness). These pure functions turn the
`(N, K)` class probabilities of ONE video, in time order, into `(N,)` labels that change rarely:

- `viterbi_decode`: the label sequence maximising sum_t log p_t(y_t) - switch_penalty * #switches.
- `median_filter_probs`: a running median of each class's probability track, then argmax.
- `decode`: picks one of them (or plain argmax) from primitive options, with the optional
  "none of the above" rule (`none_threshold`) applied consistently (see `with_none_column`).

Inputs may be numpy arrays or torch tensors; the labels come back as the same kind (torch: int64 on
the input's device). The label -1 means "none of the above".
"""

from __future__ import annotations

import numpy as np
import torch

DECODING_METHODS = ("argmax", "viterbi", "median")
NONE_LABEL = -1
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


def median_filter_probs(probs, window: int):
    """Running median (odd `window`, edges padded by repetition) of each class track, then argmax."""
    values = _as_numpy(probs)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"median window must be a positive odd number of snippets, got {window}")
    half = window // 2
    padded = np.pad(values, ((half, half), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)  # (N, K, window)
    smoothed = np.median(windows, axis=-1)
    return _like_input(np.argmax(smoothed, axis=1), probs)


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
