"""Each video's backbone features, computed once per evaluation.

The classifier baseline and head-only MAML both embed every video of an evaluation with a backbone
that does not change while they evaluate (BatchNorm normalises each video by its own items), and a
video is in many pairs (up to 100 per task, 3 repeats). :class:`VideoFeatureCache` keeps those
features from the evaluation's start to its end; outside an evaluation it is off and every call
computes. The batch contract names each episode's videos (``support_video``, ``query_video``: the
index within its dataset, -1 where unknown); :func:`episode_video_keys` turns them into cache keys.
"""

from __future__ import annotations

from typing import Callable, Hashable, Iterator

import torch


def episode_video_keys(batch: dict, set_key: Hashable) -> Iterator[tuple[tuple | None, tuple | None]]:
    """Per episode of the batch, its (demo, target) cache keys ``(set_key, video index)``; None where
    the batch names no video (-1, or no ``*_video`` entry, e.g. a demo cut short or altered)."""
    n = batch["support_x"].shape[0]
    ids = [batch.get(f"{side}_video", torch.full((n,), -1)).tolist() for side in ("support", "query")]
    for support, query in zip(*ids):
        yield tuple(None if video < 0 else (set_key, video) for video in (support, query))


class VideoFeatureCache:
    """Features by key while started (one evaluation, the weights fixed); off otherwise."""

    def __init__(self) -> None:
        self._features: dict[Hashable, torch.Tensor] | None = None

    @property
    def active(self) -> bool:
        return self._features is not None

    def start(self) -> None:
        """An evaluation starts: from now, each key is computed once."""
        self._features = {}

    def stop(self) -> None:
        """The evaluation ends (or failed): nothing outlives it."""
        self._features = None

    def __len__(self) -> int:
        return 0 if self._features is None else len(self._features)

    def get(self, key: Hashable | None, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
        """``compute()``, kept under ``key`` while started; a None key (an unnamed video) is never kept."""
        if self._features is None or key is None:
            return compute()
        if key not in self._features:
            self._features[key] = compute()
        return self._features[key]
