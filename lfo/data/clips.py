"""Reward-learning clips: frame ranges of one subtask, and the frame pairs drawn from them.

REFERENCE §4: for each subtask, the frames of target snippets labelled as that subtask, merged
into ranges; clips of <= 32 frames dropped; pairs of two distinct frame indices of one clip with
the label 1(t < t').

A *subtask* is a position in the demo's goal order: subtask k = reaching the demo's k-th goal
colour. Videos of the same task may reach the goals in another order; their clips of subtask k
are the frames where they reach that same colour.

Clip sources (``data.clip_source``):
- ``gt``: ground-truth segments of every training video;
- ``localizer``: frames of the snippets a localizer labelled k (built in the DataModule, from the
  per-snippet predictions, with :func:`snippet_clips`), plus the demo's own segments;
- ``single_demo``: the demo's own ground-truth segments only;
- ``unsegmented``: each whole video, the same clip for every subtask.

Videos are duck-typed: anything with ``frames (T, H, W, 3) uint8`` and ``labels (T,)`` colour ids
(:class:`lfo.data.reacher_videos.Video`, or synthetic sequences in tests).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from lfo.data.episodes import SNIPPET_LENGTH, SNIPPET_STRIDE, dihedral
from lfo.errors import LfoInputError

CLIP_SOURCES = ("gt", "localizer", "single_demo", "unsegmented")
# REFERENCE §4 drops clips of 32 frames or fewer
DEFAULT_MIN_CLIP_LENGTH = 33


@dataclass(frozen=True)
class Clip:
    video: int  # index into the list of videos the clips were cut from
    subtask: int
    start: int
    end: int  # exclusive

    @property
    def length(self) -> int:
        return self.end - self.start


def true_ranges(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, end), ...]`` (end exclusive) of each maximal run of True in a 1-d bool array."""
    mask = np.asarray(mask, dtype=bool)
    edges = np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), ends.tolist()))


def gt_clips(videos: Sequence, video_indices: Sequence[int], subtask_colors: Sequence[int]) -> list[Clip]:
    """Ground-truth segments: frames whose label is subtask k's colour, merged into ranges."""
    clips = []
    for v in video_indices:
        labels = np.asarray(videos[v].labels)
        for k, color in enumerate(subtask_colors):
            clips += [Clip(v, k, s, e) for s, e in true_ranges(labels == color)]
    return clips


def unsegmented_clips(videos: Sequence, video_indices: Sequence[int], n_subtasks: int) -> list[Clip]:
    """Each whole video is one clip of every subtask (the paper's no-segmentation baseline)."""
    return [Clip(v, k, 0, len(videos[v].frames)) for v in video_indices for k in range(n_subtasks)]


def snippet_clips(
    video: int,
    snippet_labels: np.ndarray,
    n_frames: int,
    n_subtasks: int,
    snippet_length: int = 16,
    snippet_stride: int = 8,
) -> list[Clip]:
    """Clips of one video from per-snippet subtask predictions (``-1`` = none of the above).

    Snippet i covers frames ``[i*stride, i*stride + length)``; the frames covered by snippets
    predicted k are merged into ranges. Overlapping snippets with different predictions put
    their shared frames into both subtasks' clips, as the original did."""
    snippet_labels = np.asarray(snippet_labels)
    clips = []
    for k in range(n_subtasks):
        covered = np.zeros(n_frames, dtype=bool)
        for i in np.flatnonzero(snippet_labels == k):
            covered[i * snippet_stride : min(i * snippet_stride + snippet_length, n_frames)] = True
        clips += [Clip(video, k, s, e) for s, e in true_ranges(covered)]
    return clips


def trim_boundary_ends(clips: Sequence[Clip], n_frames: int, trim: int) -> list[Clip]:
    """Each clip that ends before its video does (at a boundary the localizer predicted) loses its
    last ``trim`` frames. A localizer tends to end a step late: the arm still lingers at the goal
    it has just completed, so the frames past the true boundary read as the same step, and they
    are exactly the frames a time-ordering reward takes as its goal. Clips left empty are dropped."""
    if trim < 0:
        raise ValueError(f"trim must be >= 0, got {trim}")
    trimmed = [Clip(c.video, c.subtask, c.start, c.end - trim if c.end < n_frames else c.end) for c in clips]
    return [c for c in trimmed if c.length > 0]


# frames on each side of a candidate frame when looking for where motion starts
MOTION_ONSET_HALF = 8


def frame_motion(frames: np.ndarray) -> np.ndarray:
    """``(T,)`` mean absolute pixel change into each frame (the first: that of the second): how much
    moves on screen. In a reacher video only the arm moves, so it is ~0 while the arm rests."""
    frames = np.asarray(frames)
    if len(frames) < 2:
        return np.zeros(len(frames), dtype=np.float32)
    change = np.abs(np.diff(frames.astype(np.float32), axis=0)).mean(axis=tuple(range(1, frames.ndim)))
    return np.concatenate([change[:1], change]).astype(np.float32)


def motion_onset(motion: np.ndarray, frame: int, window: int, half: int = MOTION_ONSET_HALF) -> int:
    """The frame within ``window`` of ``frame`` where motion rises most: the most motion in the
    ``half`` frames from it on against the ``half`` frames before it. ``frame`` itself when the
    video is too short to look."""
    lo, hi = max(half, frame - window), min(len(motion) - half, frame + window)
    if hi < lo:
        return frame
    total = np.concatenate([[0.0], np.cumsum(motion, dtype=np.float64)])
    candidates = np.arange(lo, hi + 1)
    rise = (total[candidates + half] - total[candidates]) - (total[candidates] - total[candidates - half])
    return int(candidates[np.argmax(rise)])


def snap_boundaries(clips: Sequence[Clip], motion: np.ndarray, window: int) -> list[Clip]:
    """Each clip end and start at a predicted boundary (not at the video's ends) moves to the
    :func:`motion_onset` within ``window`` frames of it. A reacher step ends when the arm has rested
    at its goal, and the next begins as the arm sets off, so the true boundary is where motion
    starts again; the localizer's, on a 16-frame snippet grid, is often a dozen frames off."""
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    if window == 0:
        return list(clips)
    n_frames = len(motion)
    snapped = []
    for c in clips:
        start = motion_onset(motion, c.start, window) if c.start > 0 else c.start
        end = motion_onset(motion, c.end, window) if c.end < n_frames else c.end
        if end > start:
            snapped.append(Clip(c.video, c.subtask, start, end))
    return snapped


def localized_clips(video: int, snippet_labels: np.ndarray, n_frames: int, n_subtasks: int,
                    boundary_trim: int = 0, boundary_snap: int = 0, frames: np.ndarray | None = None) -> list[Clip]:
    """What ``clip_source=localizer`` cuts from one localized video (before :func:`drop_short`):
    :func:`snippet_clips` at the paper's snippet grid, then (``boundary_snap > 0``, which needs the
    video's ``frames``) :func:`snap_boundaries` on their :func:`frame_motion`, then
    :func:`trim_boundary_ends`."""
    clips = snippet_clips(video, snippet_labels, n_frames, n_subtasks, SNIPPET_LENGTH, SNIPPET_STRIDE)
    if boundary_snap:
        if frames is None or len(frames) != n_frames:
            raise ValueError(f"boundary_snap needs the video's {n_frames} frames, for their frame motion")
        clips = snap_boundaries(clips, frame_motion(frames), boundary_snap)
    return trim_boundary_ends(clips, n_frames, boundary_trim)


def most_confident(confidences: Sequence[float], fraction: float) -> list[int]:
    """Indices of the ``ceil(fraction * n)`` (at least one) highest confidences, in index order."""
    if not confidences:
        return []
    n_keep = max(1, math.ceil(fraction * len(confidences)))
    return sorted(sorted(range(len(confidences)), key=lambda i: -confidences[i])[:n_keep])


def drop_short(clips: Sequence[Clip], min_length: int = DEFAULT_MIN_CLIP_LENGTH) -> list[Clip]:
    return [c for c in clips if c.length >= min_length]


def split_videos(
    video_indices: Sequence[int], val_fraction: float, rng: np.random.Generator, keep_in_train: Sequence[int] = ()
) -> tuple[list[int], list[int]]:
    """Shuffle ``video_indices`` and hold out ``val_fraction`` of them (never those in ``keep_in_train``).

    The split is by video, not by clip, so no held-out frame was ever seen in training."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    candidates = [v for v in video_indices if v not in set(keep_in_train)]
    order = rng.permutation(len(candidates))
    n_val = max(1, round(val_fraction * len(video_indices)))
    if n_val >= len(candidates):
        raise LfoInputError(
            f"{len(video_indices)} videos cannot be split {1 - val_fraction:.0%}/{val_fraction:.0%} "
            f"with {len(keep_in_train)} kept in training; give more videos"
        )
    val = sorted(candidates[i] for i in order[:n_val])
    train = sorted(set(video_indices) - set(val))
    return train, val


def clips_by_subtask(clips: Sequence[Clip], n_subtasks: int) -> list[list[Clip]]:
    grouped: list[list[Clip]] = [[] for _ in range(n_subtasks)]
    for clip in clips:
        grouped[clip.subtask].append(clip)
    return grouped


def check_enough_clips(grouped: Sequence[Sequence[Clip]], min_clips: int, where: str) -> None:
    """Clear error before training when some subtask has fewer usable clips than needed."""
    counts = [len(c) for c in grouped]
    short = [k for k, n in enumerate(counts) if n < min_clips]
    if short:
        raise LfoInputError(
            f"{where}: subtask(s) {short} have {[counts[k] for k in short]} usable clips "
            f"(longer than {DEFAULT_MIN_CLIP_LENGTH - 1} frames unless data.min_clip_length says otherwise); "
            f"expected at least data.min_clips={min_clips} per subtask"
        )


def spearman(values: torch.Tensor) -> torch.Tensor:
    """Spearman rank correlation between a 1-d series and its time index 0..T-1. Tied values share
    their average rank, so a series that does not change scores 0 (breaking ties by time order
    would score a constant, dead reward at +1)."""
    t = values.shape[0]
    if t < 2:
        raise ValueError("spearman needs a series of at least 2 values")
    order = values.argsort(stable=True)
    _, group, counts = torch.unique_consecutive(values[order], return_inverse=True, return_counts=True)
    last = counts.cumsum(0).to(torch.float64) - 1  # 0-based rank of each group of equal values' last
    ranks = torch.empty(t, dtype=torch.float64, device=values.device)
    ranks[order] = (last - (counts - 1) / 2)[group]
    time = torch.arange(t, dtype=torch.float64, device=values.device)
    ranks, time = ranks - ranks.mean(), time - time.mean()
    if ranks.norm() == 0:
        return torch.zeros((), dtype=torch.float64, device=values.device)
    return (ranks * time).sum() / (ranks.norm() * time.norm())


class FramePairDataset(Dataset):
    """Item i: for every subtask, one frame pair from one of its clips, drawn with a generator
    seeded by ``(seed, i)``; so an index is a reproducible random draw, and any index >= 0 may be
    asked for. Train on indices that go on from epoch to epoch (``EpochSampler``, see the
    DataModule), validate on the fixed indices 0..n-1.

    Returns ``{"frames": (K, 2, H, W, 3) uint8, "label": (K,) float32}``, label = 1(t < t').

    ``augment``: both frames of a pair get the same random one of the 8 symmetries of the top-down
    view (as for localization, :func:`lfo.data.episodes.dihedral`): the time order is unchanged,
    the target layout is not, against a g that memorises the layouts of its few training videos.

    ``off_demo_frames`` ``(N, H, W, 3)`` (beyond the paper): frames of states no demo shows (the
    robot's own env at random poses). With probability ``off_demo_fraction`` a subtask's pair is
    one of them against a frame of the last ``GOAL_TAIL`` of one of its clips, in random order,
    labelled as if the off-demo frame came first: the subtask's end beats anywhere else, which the
    clips alone never say about states off their paths.

    ``near_pair_fraction`` of the pairs that are not off-demo pairs (beyond the paper) are at most
    ``near_pair_gap`` frames apart (with both: ``(1 - off_demo_fraction) * near_pair_fraction`` of all): PPO's advantages compare frames a few steps apart, where the arm moves under a pixel per
    step, while two random frames of a clip are tens of frames apart.
    """

    GOAL_TAIL = 0.1

    def __init__(self, video_frames: Sequence[np.ndarray], grouped_clips: Sequence[Sequence[Clip]],
                 length: int, seed: int = 0, augment: bool = False,
                 off_demo_frames: np.ndarray | None = None, off_demo_fraction: float = 0.0,
                 near_pair_fraction: float = 0.0, near_pair_gap: int = 8):
        if any(len(c) == 0 for c in grouped_clips):
            raise ValueError("every subtask needs at least one clip to draw pairs from")
        if any(c.length < 2 for clips in grouped_clips for c in clips):
            raise ValueError("every clip needs at least 2 frames to draw a pair of distinct frames")
        self.video_frames = video_frames
        self.grouped_clips = [list(c) for c in grouped_clips]
        self.length = int(length)
        self.seed = int(seed)
        self.augment = bool(augment)
        if not 0.0 <= off_demo_fraction <= 1.0:
            raise ValueError(f"off_demo_fraction must be in [0, 1], got {off_demo_fraction}")
        if off_demo_fraction > 0 and (off_demo_frames is None or len(off_demo_frames) == 0):
            raise ValueError("off_demo_fraction > 0 needs off_demo_frames to draw from")
        self.off_demo_frames = off_demo_frames
        self.off_demo_fraction = float(off_demo_fraction) if off_demo_frames is not None else 0.0
        if not 0.0 <= near_pair_fraction <= 1.0 or near_pair_gap < 1:
            raise ValueError(f"near pairs: expected a fraction in [0, 1] and a gap >= 1, got {near_pair_fraction}, {near_pair_gap}")
        self.near_pair_fraction, self.near_pair_gap = float(near_pair_fraction), int(near_pair_gap)

    def __len__(self) -> int:
        return self.length

    def _pair(self, rng: np.random.Generator, clip: Clip) -> tuple[np.ndarray, np.ndarray, bool]:
        frames = self.video_frames[clip.video]
        if self.off_demo_fraction and rng.random() < self.off_demo_fraction:
            tail = max(1, int(round(self.GOAL_TAIL * clip.length)))
            goal = frames[clip.start + clip.length - 1 - rng.integers(tail)]
            off_demo = self.off_demo_frames[rng.integers(len(self.off_demo_frames))]
            return (off_demo, goal, True) if rng.random() < 0.5 else (goal, off_demo, False)
        if self.near_pair_fraction and rng.random() < self.near_pair_fraction:
            t = int(rng.integers(clip.length))
            room = max(t, clip.length - 1 - t)  # the farther side always has room for the gap
            gap = int(rng.integers(1, min(self.near_pair_gap, room) + 1))
            others = [u for u in (t - gap, t + gap) if 0 <= u < clip.length]
            t_other = others[int(rng.integers(len(others)))]
        else:
            t, t_other = rng.choice(clip.length, size=2, replace=False)
        return frames[clip.start + t], frames[clip.start + t_other], bool(t < t_other)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng((self.seed, int(index)))
        pairs, labels = [], []
        for clips in self.grouped_clips:
            first, second, first_is_earlier = self._pair(rng, clips[rng.integers(len(clips))])
            pair = torch.from_numpy(np.stack([first, second]))
            if self.augment:
                pair = dihedral(pair, int(rng.integers(8)), dims=(1, 2))  # (2, H, W, 3): H, W are dims 1, 2
            pairs.append(pair)
            labels.append(float(first_is_earlier))
        return {"frames": torch.stack(pairs), "label": torch.tensor(labels, dtype=torch.float32)}


class SegmentDataset(Dataset):
    """Whole held-out segments for reward-quality metrics: item = ``{"frames": (T, H, W, 3) uint8,
    "subtask": int}``; used with ``batch_size=None`` (one variable-length segment per step)."""

    def __init__(self, video_frames: Sequence[np.ndarray], clips: Sequence[Clip]):
        self.video_frames = video_frames
        self.clips = list(clips)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        clip = self.clips[index]
        frames = self.video_frames[clip.video][clip.start : clip.end]
        return {"frames": torch.from_numpy(np.ascontiguousarray(frames)), "subtask": clip.subtask}
