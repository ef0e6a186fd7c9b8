"""Snippets, one-shot localization episodes and their collation, for every localization DataModule.

A *sequence* is one video seen as a time-ordered list of items with a global label each: a
reacher video cut into 16-frame snippets (:class:`SnippetVideo`) or a video of precomputed
feature vectors (:class:`ItemSequence`, ActivityNet). Anything with ``labels`` (N,) int64,
``task_id`` and ``items(index=None) -> (N, *item)`` tensor serves.

An *episode* pairs two sequences of one task: the demo (support) and the target (query). Labels
become episode-local by a permutation of the task's classes (``class_order[k]`` is the global
class of local label ``k``); a global label outside the task becomes ``-1`` ("none").

Randomness: training episode ``i`` is drawn from ``np.random.default_rng((seed, 0, i))`` and
evaluation repeat ``r`` from ``(seed, 1, r)``; classifier snippets come in epoch ``e``'s order
from ``(seed, 4, e)`` (:class:`ShuffledEpochSampler`), and stream position ``i`` is augmented
from ``(seed, 5, i)``; a training episode's target colours (``recolor``) come from ``(seed, 6, i)``.
Nothing depends on process state, so results are identical with any
number of DataLoader workers (nothing to reseed per worker), across runs and across a resume.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, Iterator, Mapping, Protocol, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

SNIPPET_LENGTH = 16
SNIPPET_STRIDE = 8
NONE_LABEL = -1
_TRAIN_STREAM, _EVAL_STREAM = 0, 1
# 2 and 3 are taken by the reacher DataModule's held-out split and none-of-the-above episodes
_SHUFFLE_STREAM, _AUGMENT_STREAM = 4, 5
_RECOLOR_STREAM = 6


# ----------------------------------------------------------------------------------------------
# Snippets


def snippet_windows(
    frame_labels: np.ndarray, length: int = SNIPPET_LENGTH, stride: int = SNIPPET_STRIDE, drop_mixed: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Start frames and labels of the ``length``-frame windows at ``stride``.

    A window whose frames carry more than one label is dropped when ``drop_mixed`` (the original),
    else labelled by its middle frame (``start + length // 2``: the majority label when the window
    holds one label change).
    """
    if length < 1 or stride < 1:
        raise ValueError(f"snippet length and stride must be >= 1, got length={length}, stride={stride}")
    frame_labels = np.asarray(frame_labels, dtype=np.int64)
    if frame_labels.shape[0] < length:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    windows = np.lib.stride_tricks.sliding_window_view(frame_labels, length)[::stride]
    starts = np.arange(windows.shape[0], dtype=np.int64) * stride
    if drop_mixed:
        pure = (windows == windows[:, :1]).all(axis=1)
        return starts[pure], windows[pure, 0].copy()
    return starts, windows[:, length // 2].copy()


def extract_snippets(frames: np.ndarray | torch.Tensor, starts: np.ndarray, length: int) -> torch.Tensor:
    """``(T, H, W, C)`` frames -> ``(N, C, length, H, W)`` snippets starting at ``starts`` (same dtype)."""
    frames = torch.as_tensor(frames)
    offsets = torch.as_tensor(np.asarray(starts, dtype=np.int64))[:, None] + torch.arange(length)
    return frames[offsets].permute(0, 4, 1, 2, 3)


def to_unit_float(x: torch.Tensor) -> torch.Tensor:
    """uint8 pixels -> float32 in [0, 1]; other dtypes -> float32 unchanged."""
    if x.dtype == torch.uint8:
        return x.float().div_(255.0)
    return x.float()


# the symmetries of the square image plane, k = 0 .. N_SYMMETRIES - 1 of `dihedral`
N_SYMMETRIES = 8


def dihedral(x: torch.Tensor, k: int, dims: tuple[int, int] = (-2, -1)) -> torch.Tensor:
    """One of the 8 symmetries of the square image plane (``dims``: height, width; the last two
    by default): ``k % 4`` quarter turns, mirrored (width reversed) when ``k >= 4``. For the
    top-down reacher view they keep every label (which target is being reached) while changing
    the layout, against memorising layouts (docs/diagnosis_localization.md)."""
    x = torch.rot90(x, k % 4, dims=dims)
    return x.flip(dims[1]) if k >= 4 else x


def mix_colors(x: torch.Tensor, matrix: torch.Tensor | np.ndarray, channel_dim: int = 1) -> torch.Tensor:
    """Every RGB colour of ``x`` (uint8 or float in [0, 255]) times the 3 x 3 ``matrix``
    (``rgb' = matrix @ rgb``), clamped to [0, 255]; uint8 stays uint8 (rounded)."""
    matrix = torch.as_tensor(matrix, dtype=torch.float32)
    moved = torch.movedim(x, channel_dim, -1).to(torch.float32) @ matrix.T
    moved = torch.movedim(moved, -1, channel_dim).clamp_(0.0, 255.0)
    return moved.round_().to(torch.uint8) if x.dtype == torch.uint8 else moved.to(x.dtype)


def hue_rotation_matrix(degrees: float) -> torch.Tensor:
    """The rotation of RGB space by ``degrees`` about the grey axis (Rodrigues' formula)."""
    theta = math.radians(float(degrees))
    k = torch.full((3,), 1.0 / math.sqrt(3.0), dtype=torch.float64)
    cross = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=torch.float64)
    return math.cos(theta) * torch.eye(3, dtype=torch.float64) + math.sin(theta) * cross \
        + (1.0 - math.cos(theta)) * torch.outer(k, k)


def hue_rotation(x: torch.Tensor, degrees: float, channel_dim: int = 1) -> torch.Tensor:
    """Rotate every RGB colour of ``x`` (uint8 or float in [0, 255]) about the grey axis by
    ``degrees``: hues turn, greys (the reacher's floor) stay, and so does brightness up to the
    clamping to [0, 255] (red at 60 degrees becomes (170, 170, 0)). 120 degrees maps
    red to green exactly. Used on whole episodes (demo and target alike), where labels are the
    demo's steps, not colours."""
    return mix_colors(x, hue_rotation_matrix(degrees), channel_dim)


def random_color_mixing(rng: np.random.Generator, strength: float) -> np.ndarray:
    """A random 3 x 3 colour matrix near the identity: each channel's gain from U(1 - strength, 1),
    and each channel takes U(0, strength / 2) of each other channel. Panel A's training colours
    are (1, .67, 0), (0, .67, 1), (1, 1, 0) and (0, 0, 1): red is always 1 - blue, and
    no channel takes a middle value but green's .67. Mixed colours leave that plane, so the
    features must read each channel (docs/results.md, Table I panel A, thirteenth session)."""
    if not 0.0 <= strength < 1.0:
        raise ValueError(f"colour mixing strength: expected a number in [0, 1), got {strength!r}")
    gains = rng.uniform(1.0 - strength, 1.0, size=3)
    mixing = rng.uniform(0.0, strength / 2.0, size=(3, 3))
    return np.where(np.eye(3, dtype=bool), gains[:, None], mixing)


# the 6 orders of the R, G, B channels: isometries of the colour cube that keep greys grey and
# map a saturated colour to a saturated one (hue h -> +-h + 120 k)
CHANNEL_ORDERS = tuple(itertools.permutations(range(3)))


class LabelledSequence(Protocol):
    """What episodes are built from: a time-ordered sequence of items with a global label each."""

    labels: np.ndarray
    task_id: int

    def items(self, index=None) -> torch.Tensor: ...


@dataclass
class SnippetVideo:
    """A video kept as uint8 frames; its snippets are cut (vectorised) when asked for."""

    frames: np.ndarray  # (T, H, W, C) uint8
    starts: np.ndarray  # (N,) first frame of each snippet
    labels: np.ndarray  # (N,) global label of each snippet
    task_id: int
    length: int = SNIPPET_LENGTH

    @classmethod
    def from_frames(
        cls,
        frames: np.ndarray,
        frame_labels: np.ndarray,
        task_id: int,
        length: int = SNIPPET_LENGTH,
        stride: int = SNIPPET_STRIDE,
        drop_mixed: bool = True,
    ) -> "SnippetVideo":
        if frames.ndim != 4 or frames.shape[0] != len(frame_labels):
            raise ValueError(
                f"expected frames (T, H, W, C) with one label per frame, got {frames.shape} and {len(frame_labels)} labels"
            )
        starts, labels = snippet_windows(frame_labels, length, stride, drop_mixed)
        return cls(frames, starts, labels, int(task_id), length)

    def __len__(self) -> int:
        return len(self.labels)

    def items(self, index=None) -> torch.Tensor:
        """``(N, C, length, H, W)`` uint8 snippets (all, or those at ``index``)."""
        starts = self.starts if index is None else self.starts[index]
        return extract_snippets(self.frames, np.atleast_1d(starts), self.length)


@dataclass
class ItemSequence:
    """A sequence of precomputed items, e.g. one C3D feature vector per snippet."""

    values: torch.Tensor  # (N, *item)
    labels: np.ndarray  # (N,)
    task_id: int

    def __len__(self) -> int:
        return len(self.labels)

    def items(self, index=None) -> torch.Tensor:
        values = torch.as_tensor(self.values)
        return values if index is None else values[torch.as_tensor(np.atleast_1d(index))]


# ----------------------------------------------------------------------------------------------
# Episodes


def local_labels(global_labels: np.ndarray, class_order: Sequence[int]) -> np.ndarray:
    """Global labels -> episode-local ``0..K-1`` by position in ``class_order``; others -> -1."""
    global_labels = np.asarray(global_labels, dtype=np.int64)
    local = np.full(global_labels.shape, NONE_LABEL, dtype=np.int64)
    for k, cls in enumerate(class_order):
        local[global_labels == cls] = k
    return local


def make_episode(
    demo: LabelledSequence,
    target: LabelledSequence,
    class_order: Sequence[int],
    repeat: int = 0,
    demo_index: int = -1,
    target_index: int = -1,
) -> dict:
    """One episode as a dict of unbatched tensors (see :func:`collate_episodes`). The indices
    name the two videos within their dataset (-1: unknown), so that a module can cache work
    done per video (the classifier's features) across the episodes of an evaluation."""
    return {
        "support_x": demo.items(),
        "support_y": torch.from_numpy(local_labels(demo.labels, class_order)),
        "query_x": target.items(),
        "query_y": torch.from_numpy(local_labels(target.labels, class_order)),
        "n_way": len(class_order),
        "task_id": int(demo.task_id),
        "repeat": int(repeat),
        "support_video": int(demo_index),
        "query_video": int(target_index),
    }


def task_classes_of(sequences: Sequence[LabelledSequence]) -> dict[int, tuple[int, ...]]:
    """Each task's classes: the sorted union of its sequences' labels ("none" excluded)."""
    classes: dict[int, set[int]] = {}
    for seq in sequences:
        classes.setdefault(int(seq.task_id), set()).update(int(v) for v in np.unique(seq.labels))
    return {task: tuple(sorted(c - {NONE_LABEL})) for task, c in classes.items()}


def _videos_by_task(sequences: Sequence[LabelledSequence]) -> dict[int, list[int]]:
    by_task: dict[int, list[int]] = {}
    for i, seq in enumerate(sequences):
        by_task.setdefault(int(seq.task_id), []).append(i)
    return by_task


class EpisodeDataset(Dataset):
    """Training episodes: a task uniformly at random, two distinct videos of it (demo, target),
    a random order of the task's classes. Episode ``i`` depends only on ``(seed, i)``; pair it
    with :class:`EpochSampler` so that every epoch draws new episodes."""

    def __init__(
        self,
        sequences: Sequence[LabelledSequence],
        episodes_per_epoch: int,
        seed: int = 0,
        task_classes: Mapping[int, Sequence[int]] | None = None,
        augment: bool = False,
        hue_shift: bool = False,
        channel_permute: bool = False,
        color_mix: float = 0.0,
        recolor: Callable[[np.random.Generator, list, list[int]], list] | None = None,
    ):
        if episodes_per_epoch < 1:
            raise ValueError(f"episodes_per_epoch must be >= 1, got {episodes_per_epoch}")
        self.sequences = list(sequences)
        self.task_classes = dict(task_classes) if task_classes is not None else task_classes_of(self.sequences)
        self.videos_of_task = {t: v for t, v in sorted(_videos_by_task(self.sequences).items()) if len(v) >= 2}
        if not self.videos_of_task:
            raise ValueError("episodic sampling needs a task with at least 2 videos; no task has")
        self.tasks = list(self.videos_of_task)
        self.episodes_per_epoch = int(episodes_per_epoch)
        self.seed = int(seed)
        # image sequences only: a random symmetry of the image plane per video
        self.augment = bool(augment)
        # RGB image sequences only: one random hue rotation per episode, the same for demo and
        # target, so that the backbone sees target colours beyond the training ones
        self.hue_shift = bool(hue_shift)
        # RGB image sequences only: one random order of the colour channels per episode, demo and
        # target alike; unlike a hue rotation, saturated colours stay as saturated as the palette's
        self.channel_permute = bool(channel_permute)
        # RGB image sequences only: one random_color_mixing matrix per episode (0: none), demo and
        # target alike
        self.color_mix = float(color_mix)
        # stored RGB videos only: (rng, [demo, target], their indices) -> the two videos to use,
        # e.g. lfo.data.target_recoloring.TargetRecoloring; its draws come from a stream of their own
        self.recolor = recolor

    def __len__(self) -> int:
        return self.episodes_per_epoch

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng((self.seed, _TRAIN_STREAM, int(index)))
        task = self.tasks[rng.integers(len(self.tasks))]
        demo, target = rng.choice(self.videos_of_task[task], size=2, replace=False)
        class_order = rng.permutation(np.asarray(self.task_classes[task]))
        demo_video, target_video = self.sequences[demo], self.sequences[target]
        if self.recolor is not None:
            recolor_rng = np.random.default_rng((self.seed, _RECOLOR_STREAM, int(index)))
            demo_video, target_video = self.recolor(recolor_rng, [demo_video, target_video], [int(demo), int(target)])
        episode = make_episode(demo_video, target_video, class_order.tolist(), 0, demo, target)
        if self.augment:
            for side in ("support_x", "query_x"):
                episode[side] = dihedral(episode[side], int(rng.integers(N_SYMMETRIES)))
        if self.hue_shift:
            degrees = rng.uniform(0.0, 360.0)
            for side in ("support_x", "query_x"):
                episode[side] = hue_rotation(episode[side], degrees)
        if self.channel_permute:
            order = list(CHANNEL_ORDERS[int(rng.integers(len(CHANNEL_ORDERS)))])
            if episode["support_x"].ndim < 2 or episode["support_x"].shape[1] != 3:
                raise ValueError(f"channel_permute reorders RGB channels (items (C=3, ...)); these items have shape "
                                 f"{tuple(episode['support_x'].shape[1:])}")
            for side in ("support_x", "query_x"):
                episode[side] = episode[side][:, order]
        if self.color_mix > 0.0:
            matrix = random_color_mixing(rng, self.color_mix)
            for side in ("support_x", "query_x"):
                episode[side] = mix_colors(episode[side], matrix)
        return episode


class EpochSampler(DistributedSampler):
    """Indices ``epoch * n .. (epoch + 1) * n - 1``: fresh episodes each epoch, no shared RNG state.
    Lightning calls ``set_epoch`` at the start of every epoch.

    - ``rank`` / ``world_size`` (DDP; null: from the initialised process group, else 0 / 1):
      process ``rank`` takes every ``world_size``-th index of the epoch from its ``rank``-th, so a
      step of W processes with B episodes each uses the same W*B episodes as one process with
      W*B. A ``DistributedSampler``, so that Lightning does not wrap it in its own, shuffling one.
    - ``start``: the first epoch iterated begins ``start`` indices later (a run resumed mid-epoch
      continues the stream where it stopped). The length stays the epoch's: Lightning stops the
      resumed epoch at the epoch's batch count, before the extra indices.
    """

    def __init__(self, n: int, start: int = 0, rank: int | None = None, world_size: int | None = None):
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        if world_size is None:
            world_size = torch.distributed.get_world_size() if distributed else 1
        if rank is None:
            rank = torch.distributed.get_rank() if distributed else 0
        super().__init__(range(int(n)), num_replicas=world_size, rank=rank, shuffle=False)
        self.n, self.start = int(n), int(start)

    def __len__(self) -> int:
        return math.ceil(self.n / self.num_replicas)

    def __iter__(self) -> Iterator[int]:
        first = self.epoch * self.n + self.start + self.rank
        self.start = 0  # only the resumed epoch skips
        return iter(range(first, first + len(self) * self.num_replicas, self.num_replicas))

    def skip_batches(self, batches: int, batch_size: int, drop_last: bool) -> "EpochSampler":
        """Resume after ``batches`` steps of ``batch_size`` items per process into the epoch (a
        checkpoint of the epoch's last step resumes at the next epoch's start: nothing skipped)."""
        per_epoch = len(self) // batch_size if drop_last else math.ceil(len(self) / batch_size)
        self.start = int(batches) * batch_size * self.num_replicas if batches < per_epoch else 0
        return self


def batches_done_this_epoch(trainer) -> int:
    """Training steps a run already took in its current epoch (0 without a trainer): non-zero only
    when resuming mid-epoch (``ckpt_path=``), where Lightning restores its loop counters before it
    asks for the train loader. :meth:`EpochSampler.skip_batches` them, so that the stream of training
    items is a function of (seed, step) whether or not the run was interrupted."""
    if trainer is None:
        return 0
    return int(trainer.fit_loop.epoch_loop.batch_progress.current.completed)


class ShuffledEpochSampler(EpochSampler):
    """:class:`EpochSampler` over a finite dataset, in a fresh order each epoch: stream position
    ``epoch * n + j`` becomes ``epoch * n + order[j % n]``, with ``order`` the permutation of
    ``0..n-1`` drawn from ``(seed, epoch)`` alone. Datasets take the item ``index % n`` (the
    epoch stays in the index for per-epoch augmentation, :class:`SnippetDataset`).

    Everything else is EpochSampler's: ``start`` resumes mid-epoch in the same order, and under
    DDP the processes share each step as one process would take it (positions past ``n`` wrap,
    as DistributedSampler pads)."""

    def __init__(self, n: int, seed: int, start: int = 0, rank: int | None = None, world_size: int | None = None):
        super().__init__(n, start=start, rank=rank, world_size=world_size)
        self.seed = int(seed)

    def __iter__(self) -> Iterator[int]:
        offset = self.epoch * self.n
        order = np.random.default_rng((self.seed, _SHUFFLE_STREAM, self.epoch)).permutation(self.n)
        return iter([offset + int(order[(position - offset) % self.n]) for position in super().__iter__()])



@dataclass(frozen=True)
class EvaluationPair:
    repeat: int
    task_id: int
    demo: int  # index into the evaluated sequences
    target: int
    class_order: tuple[int, ...]


def evaluation_pairs(
    sequences: Sequence[LabelledSequence],
    repeats: int = 3,
    max_pairs_per_task: int = 100,
    seed: int = 0,
    task_classes: Mapping[int, Sequence[int]] | None = None,
) -> list[EvaluationPair]:
    """The evaluation protocol's episodes: per repeat and task, the ordered pairs of distinct
    videos (a random ``max_pairs_per_task`` of them when there are more), each with a random
    class order. Repeat ``r`` is drawn from ``(seed, 1, r)``; tasks with < 2 videos give none."""
    if repeats < 1 or max_pairs_per_task < 1:
        raise ValueError(f"repeats and max_pairs_per_task must be >= 1, got {repeats} and {max_pairs_per_task}")
    sequences = list(sequences)
    task_classes = dict(task_classes) if task_classes is not None else task_classes_of(sequences)
    candidates = {task: list(itertools.permutations(videos, 2)) for task, videos in _videos_by_task(sequences).items()}
    return sample_pairs(candidates, task_classes, repeats, max_pairs_per_task, seed, _EVAL_STREAM)


def sample_pairs(candidates: dict[int, list[tuple[int, int]]], task_classes: dict[int, tuple[int, ...]],
                 repeats: int, max_pairs_per_task: int, seed: int, stream: int) -> list[EvaluationPair]:
    """Per repeat (its own generator from ``(seed, stream, repeat)``) and task (sorted): at most
    ``max_pairs_per_task`` of the task's candidate (demo, target) pairs, each with a random class order."""
    pairs = []
    for repeat in range(repeats):
        rng = np.random.default_rng((int(seed), stream, repeat))
        for task, ordered in sorted(candidates.items()):
            if len(ordered) > max_pairs_per_task:
                chosen = np.sort(rng.choice(len(ordered), size=max_pairs_per_task, replace=False))
                ordered = [ordered[i] for i in chosen]
            for demo, target in ordered:
                order = tuple(int(c) for c in rng.permutation(np.asarray(task_classes[task])))
                pairs.append(EvaluationPair(repeat, task, demo, target, order))
    return pairs


class EvaluationDataset(Dataset):
    """The episodes of :func:`evaluation_pairs`, in order; each carries its ``repeat``."""

    def __init__(self, sequences: Sequence[LabelledSequence], pairs: Sequence[EvaluationPair]):
        self.sequences, self.pairs = list(sequences), list(pairs)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        p = self.pairs[index]
        return make_episode(self.sequences[p.demo], self.sequences[p.target], p.class_order, p.repeat, p.demo, p.target)


def _pad(tensors: list[torch.Tensor], fill) -> tuple[torch.Tensor, torch.Tensor]:
    longest = max(t.shape[0] for t in tensors)
    out = tensors[0].new_full((len(tensors), longest, *tensors[0].shape[1:]), fill)
    mask = torch.zeros(len(tensors), longest, dtype=torch.bool)
    for b, t in enumerate(tensors):
        out[b, : t.shape[0]] = t
        mask[b, : t.shape[0]] = True
    return out, mask


def collate_episodes(episodes: list[dict], as_float: bool = True) -> dict:
    """Episodes -> the batch of docs/architecture.md: items padded to the longest video and
    masked (padding labels are -1 but masked out); uint8 pixels become float [0, 1]."""
    n_ways = {e["n_way"] for e in episodes}
    if len(n_ways) != 1:
        raise ValueError(f"episodes of one batch must share n_way, got {sorted(n_ways)}")
    batch = {}
    for side in ("support", "query"):
        x, mask = _pad([e[f"{side}_x"] for e in episodes], 0)
        y, _ = _pad([e[f"{side}_y"] for e in episodes], NONE_LABEL)
        batch[f"{side}_x"] = to_unit_float(x) if as_float else x
        batch[f"{side}_y"], batch[f"{side}_mask"] = y, mask
    batch["n_way"] = n_ways.pop()
    batch["task_id"] = torch.tensor([e["task_id"] for e in episodes], dtype=torch.long)
    batch["repeat"] = torch.tensor([e.get("repeat", 0) for e in episodes], dtype=torch.long)
    for key in ("support_video", "query_video"):  # optional: -1 where unknown
        batch[key] = torch.tensor([e.get(key, -1) for e in episodes], dtype=torch.long)
    return batch


# ----------------------------------------------------------------------------------------------
# Plain classification over global classes (the classifier baseline)


class SnippetDataset(Dataset):
    """Every item of the given sequences, labelled by its global class re-indexed ``0..C-1`` in
    the order of ``classes``. Index ``i`` is item ``i % len(self)``, so that a
    :class:`ShuffledEpochSampler`'s stream positions (``epoch * n + item``) can be fed directly."""

    def __init__(self, sequences: Sequence[LabelledSequence], classes: Sequence[int], augment: bool = False,
                 seed: int = 0, permuted_labels: np.ndarray | None = None, color_mix: float = 0.0):
        self.sequences = list(sequences)
        # image snippets only: a random symmetry of the image plane per snippet and epoch, drawn
        # from (seed, stream position): the same with any number of workers and after a resume
        self.augment = bool(augment)
        # RGB snippets only: (C, 6) labels, [c, o] being the label of class c's snippet with its
        # channels in CHANNEL_ORDERS[o] (the colour it then shows); None: no channel permutation
        if permuted_labels is not None:
            permuted_labels = np.asarray(permuted_labels, dtype=np.int64)
            if permuted_labels.shape != (len(classes), len(CHANNEL_ORDERS)):
                raise ValueError(f"permuted_labels: expected shape ({len(classes)}, {len(CHANNEL_ORDERS)}) "
                                 f"(classes x channel orders), got {permuted_labels.shape}")
        self.permuted_labels = permuted_labels
        # RGB snippets only: one random_color_mixing matrix per snippet (0: none); the label stays
        # the snippet's colour, so the strength must keep the training colours apart
        self.color_mix = float(color_mix)
        self.seed = int(seed)
        self.classes = [int(c) for c in classes]
        lengths = [len(s.labels) for s in self.sequences]
        self.owner = np.repeat(np.arange(len(self.sequences)), lengths)
        self.position = np.concatenate([np.arange(n) for n in lengths]) if lengths else np.zeros(0, dtype=np.int64)
        labels = np.concatenate([s.labels for s in self.sequences]) if lengths else np.zeros(0, dtype=np.int64)
        self.targets = local_labels(labels, self.classes)
        if (self.targets == NONE_LABEL).any():
            unknown = sorted(set(labels[self.targets == NONE_LABEL].tolist()))
            raise ValueError(f"labels {unknown} are not among the classes {self.classes}")

    def __len__(self) -> int:
        return len(self.targets)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, int]:
        position, index = int(index), int(index) % len(self)
        seq = self.sequences[self.owner[index]]
        item, label = seq.items(self.position[index])[0], int(self.targets[index])
        rng = np.random.default_rng((self.seed, _AUGMENT_STREAM, position))
        if self.augment:
            item = dihedral(item, int(rng.integers(N_SYMMETRIES)))
        if self.permuted_labels is not None:
            order = int(rng.integers(len(CHANNEL_ORDERS)))
            item, label = item[list(CHANNEL_ORDERS[order])], int(self.permuted_labels[label, order])
        if self.color_mix > 0.0:
            item = mix_colors(item, random_color_mixing(rng, self.color_mix), channel_dim=0)
        return item, label


def collate_snippets(items: list[tuple[torch.Tensor, int]], as_float: bool = True) -> dict:
    """``{"x": (B, *item) float, "y": (B,) long}``."""
    x = torch.stack([x for x, _ in items])
    return {"x": to_unit_float(x) if as_float else x, "y": torch.tensor([y for _, y in items], dtype=torch.long)}
