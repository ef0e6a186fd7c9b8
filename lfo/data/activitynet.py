"""ActivityNet v1.3 C3D features: a lazy reader of the official files and pseudo-task episodes.

The official release is a pair of files (REFERENCE §5):

- ``sub_activitynet_v1-3.c3d.hdf5``: ``f["v_<youtube_id>"]["c3d_features"]`` is a float array
  ``(T, 500)``, one PCA-reduced C3D vector per 16-frame clip at a stride of 8 frames;
- ``activity_net.v1-3.min.json``: ``database[<youtube_id>]`` (no ``v_`` prefix) with ``subset``,
  ``duration`` (seconds) and ``annotations`` (``[{"segment": [start_s, end_s], "label": ...}]``).

No frame rate is given, so a time ``t`` maps to feature index ``floor(t / duration * T)``.

The feature file is several GB. :class:`ActivityNetFeatures` keeps only an index in memory (one
small record per annotated segment) and reads the rows of one segment when asked; the HDF5 file
is opened once per process, so DataLoader workers each get their own handle.

A pseudo-task (the paper's construction for single-activity videos) concatenates one random
segment of each of ``n_way`` random activities into a demo video; the target video is ``n_way``
more segments of the same activities from other videos; labels are permuted per episode.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from lfo.data.episodes import ItemSequence, make_episode
from lfo.errors import LfoInputError

log = logging.getLogger(__name__)

FEATURES_FILENAME = "sub_activitynet_v1-3.c3d.hdf5"
ANNOTATIONS_FILENAME = "activity_net.v1-3.min.json"
FEATURES_ENV = "LFO_ACTIVITYNET_FEATURES"
ANNOTATIONS_ENV = "LFO_ACTIVITYNET_ANNOTATIONS"
FEATURES_KEY = "c3d_features"
FEATURE_DIM = 500
SUBSETS = ("training", "validation", "testing")
# the subsets whose segments are read (the "testing" videos have no annotations)
INDEXED_SUBSETS = ("training", "validation")

_WHERE_TO_GET = {
    "features": (
        "the C3D features release of the ActivityNet challenge "
        "(http://activity-net.org/challenges/2016/download.html, 'C3D features', "
        f"file {FEATURES_FILENAME})"
    ),
    "annotations": (
        "the official ActivityNet site (http://activity-net.org/download.html, "
        f"v1.3 annotations, file {ANNOTATIONS_FILENAME})"
    ),
}
_CONFIG_KEY = {"features": "data.features_path", "annotations": "data.annotations_path"}
_ENV_VAR = {"features": FEATURES_ENV, "annotations": ANNOTATIONS_ENV}


class ActivityNetDataError(LfoInputError):
    """A missing or malformed ActivityNet file. The message is written for the user: scripts
    print it without a traceback."""


def resolve_paths(
    features_path: str | os.PathLike | None, annotations_path: str | os.PathLike | None
) -> tuple[Path, Path]:
    """The two files, from the config values or else the environment variables; both must exist."""
    given = {"features": features_path, "annotations": annotations_path}
    resolved = {}
    for kind, value in given.items():
        value = value or os.environ.get(_ENV_VAR[kind])
        if not value:
            raise ActivityNetDataError(
                f"No ActivityNet {kind} file was given. Download it from {_WHERE_TO_GET[kind]}, "
                f"then set {_CONFIG_KEY[kind]}=/path/to/it on the command line or the "
                f"environment variable {_ENV_VAR[kind]}."
            )
        path = Path(value).expanduser()
        if not path.is_file():
            raise ActivityNetDataError(
                f"ActivityNet {kind} file not found: {path}. Download it from "
                f"{_WHERE_TO_GET[kind]}, then point {_CONFIG_KEY[kind]}= (or the environment "
                f"variable {_ENV_VAR[kind]}) at it."
            )
        resolved[kind] = path
    return resolved["features"], resolved["annotations"]


def time_to_index(t: float, duration: float, n_features: int) -> int:
    """Feature index of time ``t`` (seconds): ``floor(t / duration * T)``, kept inside ``[0, T-1]``."""
    return min(n_features - 1, max(0, math.floor(t / duration * n_features)))


def segment_rows(
    start_s: float, end_s: float, duration: float, n_features: int
) -> tuple[int, int] | None:
    """Inclusive feature-row range ``(first, last)`` of a segment, clipped to the video.

    Segments that run past the duration (common in the release) are clipped to it; a segment
    that is empty after clipping gives None.
    """
    start_s, end_s = max(0.0, start_s), min(duration, end_s)
    if end_s <= start_s:
        return None
    return time_to_index(start_s, duration, n_features), time_to_index(end_s, duration, n_features)


@dataclass(frozen=True)
class Segment:
    """One annotated segment: the rows ``first..last`` (inclusive, full-rate indices) of a video."""

    video_id: str  # youtube id, without the HDF5 "v_" prefix
    label: str
    subset: str
    first: int
    last: int


def _load_annotations(path: Path) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:  # the latter: a binary file, e.g. the features
        raise ActivityNetDataError(
            f"{path}: not a valid JSON file ({err}); expected the official {ANNOTATIONS_FILENAME}."
        ) from None
    if not isinstance(data, dict) or not isinstance(data.get("database"), dict):
        raise ActivityNetDataError(
            f"{path}: expected a JSON object with a 'database' mapping (youtube id -> entry), "
            f"as in the official {ANNOTATIONS_FILENAME}."
        )
    return data["database"]


def _parse_entry(path: Path, video_id: str, entry: dict) -> tuple[str, float, list[tuple[float, float, str]]]:
    """(subset, duration, [(start_s, end_s, label)]) of one database entry, validated."""
    where = f"{path}: database[{video_id!r}]"
    if not isinstance(entry, dict):
        raise ActivityNetDataError(f"{where}: expected an object, got {type(entry).__name__}.")
    subset = entry.get("subset")
    if subset not in SUBSETS:
        raise ActivityNetDataError(f"{where}['subset']: expected one of {SUBSETS}, got {subset!r}.")
    duration = entry.get("duration")
    if not isinstance(duration, (int, float)) or not duration > 0:
        raise ActivityNetDataError(
            f"{where}['duration']: expected a positive number of seconds, got {duration!r}."
        )
    # "testing" entries carry no (or an empty) annotation list; the others must have the key
    if subset != "testing" and "annotations" not in entry:
        raise ActivityNetDataError(
            f"{where}['annotations']: missing; expected a list of {{'segment': [start_s, end_s], 'label': <class name>}} "
            f"for a {subset!r} video."
        )
    annotations = entry.get("annotations") or []
    parsed = []
    for i, ann in enumerate(annotations):
        segment = ann.get("segment") if isinstance(ann, dict) else None
        label = ann.get("label") if isinstance(ann, dict) else None
        if (
            not isinstance(segment, (list, tuple))
            or len(segment) != 2
            or not all(isinstance(s, (int, float)) for s in segment)
            or not isinstance(label, str)
        ):
            raise ActivityNetDataError(
                f"{where}['annotations'][{i}]: expected {{'segment': [start_s, end_s], "
                f"'label': <class name>}}, got {ann!r}."
            )
        parsed.append((float(segment[0]), float(segment[1]), label))
    return subset, float(duration), parsed


class ActivityNetFeatures:
    """Index of the annotated segments of the official file pair, and lazy reads of their rows.

    Args:
        features_path, annotations_path: the two official files (see :func:`resolve_paths`).
        feature_stride: 1 keeps every vector (16-frame clips every 8 frames); 2 keeps every
            other one, i.e. one vector per 16 frames as in the paper.
        subsets: subsets to index (``testing`` has no annotations and is never needed).

    Attributes:
        segments: every usable annotated segment.
        n_missing_videos: annotated videos absent from the HDF5 file (skipped).
        n_unannotated_videos: entries without annotations (the ``testing`` subset).
        n_dropped_segments: segments empty after clipping to the video's duration.
    """

    def __init__(
        self,
        features_path: str | os.PathLike,
        annotations_path: str | os.PathLike,
        feature_stride: int = 1,
        subsets: tuple[str, ...] = INDEXED_SUBSETS,
    ):
        if feature_stride not in (1, 2):
            raise LfoInputError(f"feature_stride: expected 1 or 2, got {feature_stride!r}")
        self.features_path = Path(features_path)
        self.annotations_path = Path(annotations_path)
        self.feature_stride = feature_stride
        self._file: h5py.File | None = None
        self._file_pid: int | None = None

        database = _load_annotations(self.annotations_path)
        self.segments: list[Segment] = []
        self.n_missing_videos = 0
        self.n_unannotated_videos = 0
        self.n_dropped_segments = 0
        self.n_clipped_segments = 0
        self.lengths: dict[str, int] = {}  # full-rate number of vectors per indexed video
        try:
            h5 = h5py.File(self.features_path, "r")
        except OSError as err:
            raise ActivityNetDataError(
                f"{self.features_path}: cannot be read as an HDF5 file ({err}); expected the "
                f"official {FEATURES_FILENAME}."
            ) from None
        with h5:
            for video_id, entry in database.items():
                subset, duration, annotations = _parse_entry(self.annotations_path, video_id, entry)
                if not annotations:
                    self.n_unannotated_videos += 1
                    continue
                if subset not in subsets:
                    continue
                n_features = self._video_length(h5, video_id)
                if n_features is None:
                    self.n_missing_videos += 1
                    continue
                self.lengths[video_id] = n_features
                for start_s, end_s, label in annotations:
                    rows = segment_rows(start_s, end_s, duration, n_features)
                    if rows is None:
                        self.n_dropped_segments += 1
                        continue
                    self.n_clipped_segments += end_s > duration or start_s < 0
                    self.segments.append(Segment(video_id, label, subset, *rows))
        if not self.segments:
            raise ActivityNetDataError(
                f"{self.annotations_path}: no annotated segment of subsets {list(subsets)} has "
                f"features in {self.features_path}; are the two files from the same release?"
            )
        if self.n_missing_videos:
            log.warning(
                "ActivityNet: skipped %d annotated videos that are absent from %s",
                self.n_missing_videos, self.features_path,
            )
        log.info(
            "ActivityNet: %d segments of %d videos indexed (%d clipped to the duration, %d empty "
            "after clipping dropped; %d entries without annotations)",
            len(self.segments), len(self.lengths), self.n_clipped_segments,
            self.n_dropped_segments, self.n_unannotated_videos,
        )

    def _video_length(self, h5: h5py.File, video_id: str) -> int | None:
        """Full-rate T of a video from the dataset's metadata (no data read); None if absent."""
        group = h5.get(f"v_{video_id}")
        if group is None:
            return None
        where = f"{self.features_path}: video v_{video_id}"
        if not isinstance(group, h5py.Group) or FEATURES_KEY not in group:
            raise ActivityNetDataError(f"{where}: expected a group with a '{FEATURES_KEY}' dataset.")
        dataset = group[FEATURES_KEY]
        if dataset.ndim != 2 or dataset.shape[1] != FEATURE_DIM or dataset.shape[0] == 0:
            raise ActivityNetDataError(
                f"{where}/{FEATURES_KEY}: expected shape (T>0, {FEATURE_DIM}), got {dataset.shape}."
            )
        if dataset.dtype.kind != "f":
            raise ActivityNetDataError(
                f"{where}/{FEATURES_KEY}: expected floating-point values, got dtype {dataset.dtype}."
            )
        return int(dataset.shape[0])

    # -- lazy reading -----------------------------------------------------------------------
    def _h5(self) -> h5py.File:
        # One handle per process: an h5py handle must not cross a fork into DataLoader workers.
        if self._file is None or self._file_pid != os.getpid():
            self._file = h5py.File(self.features_path, "r")
            self._file_pid = os.getpid()
        return self._file

    def __getstate__(self):  # pickled into spawned workers without the open handle
        state = self.__dict__.copy()
        state["_file"], state["_file_pid"] = None, None
        return state

    def close(self) -> None:
        if self._file is not None and self._file_pid == os.getpid():
            self._file.close()
        self._file, self._file_pid = None, None

    def segment_length(self, segment: Segment) -> int:
        """Number of vectors :meth:`read` returns for ``segment`` (after the stride)."""
        k = self.feature_stride
        return segment.last // k - segment.first // k + 1

    def read(self, segment: Segment, offset: int = 0, length: int | None = None) -> np.ndarray:
        """The ``(L, 500)`` float32 vectors of a segment (optionally a window of it), read from disk.

        With ``feature_stride=2`` the video is the sequence of rows 0, 2, 4, ... and the segment
        covers strided indices ``first // 2 .. last // 2``.
        """
        k = self.feature_stride
        first, last = segment.first // k, segment.last // k
        if length is not None:
            first, last = first + offset, min(last, first + offset + length - 1)
        rows = self._h5()[f"v_{segment.video_id}"][FEATURES_KEY][k * first : k * last + 1 : k]
        rows = np.asarray(rows, dtype=np.float32)
        if not np.isfinite(rows).all():
            raise ActivityNetDataError(
                f"{self.features_path}: video v_{segment.video_id}/{FEATURES_KEY} has non-finite "
                f"values in rows {k * first}..{k * last}."
            )
        return rows

    def class_names(self) -> list[str]:
        return sorted({s.label for s in self.segments})


def split_classes(
    class_names: list[str], meta_train_fraction: float = 0.8, seed: int = 0, n_classes: int | None = None
) -> dict[str, list[str]]:
    """Deterministic split of the activities into meta-train and meta-test classes.

    The sorted names are shuffled with ``seed``; ``n_classes`` (if given) keeps only that many,
    e.g. 100 to match the paper's count; the first ``meta_train_fraction`` become meta-train.
    """
    names = sorted(class_names)
    order = np.random.default_rng(seed).permutation(len(names))
    chosen = [names[i] for i in order[: n_classes or len(names)]]
    n_train = round(meta_train_fraction * len(chosen))
    if not 0 < n_train < len(chosen):
        raise LfoInputError(
            f"class split: {len(chosen)} classes with meta_train_fraction={meta_train_fraction} "
            "leaves one side empty"
        )
    return {"meta_train": sorted(chosen[:n_train]), "meta_test": sorted(chosen[n_train:])}


class SegmentPool:
    """The segments of some classes and subsets, grouped by class and then by video."""

    def __init__(self, segments: list[Segment], classes: list[str], subsets: tuple[str, ...]):
        wanted = set(classes)
        self.by_class: dict[str, dict[str, list[Segment]]] = defaultdict(lambda: defaultdict(list))
        for s in segments:
            if s.label in wanted and s.subset in subsets:
                self.by_class[s.label][s.video_id].append(s)
        self.by_class = {c: dict(v) for c, v in self.by_class.items()}
        # A class needs two videos: one for the demo and another for the target.
        self.episode_classes = sorted(c for c, videos in self.by_class.items() if len(videos) >= 2)
        self.classes = sorted(self.by_class)

    def __len__(self) -> int:
        return sum(len(segs) for videos in self.by_class.values() for segs in videos.values())

    def random_segment(self, rng: np.random.Generator, label: str, exclude_videos=()) -> Segment | None:
        videos = [v for v in self.by_class[label] if v not in exclude_videos]
        if not videos:
            return None
        segments = self.by_class[label][videos[rng.integers(len(videos))]]
        return segments[rng.integers(len(segments))]


@dataclass
class PseudoTask:
    """Segments of the demo and the target, in time order, with their episode-local labels."""

    classes: list[str]  # class of local label i is classes[i]
    demo: list[tuple[Segment, int]]
    target: list[tuple[Segment, int]]


def sample_pseudo_task(pool: SegmentPool, rng: np.random.Generator, n_way: int = 5) -> PseudoTask:
    """One pseudo-task: ``n_way`` random activities, one segment each for the demo (random order)
    and one more each, from other videos, for the target (another random order)."""
    if len(pool.episode_classes) < n_way:
        raise ActivityNetDataError(
            f"pseudo-tasks need {n_way} activities with at least two videos each; this split has "
            f"only {len(pool.episode_classes)} ({pool.episode_classes})."
        )
    for _ in range(100):
        picked = rng.choice(len(pool.episode_classes), size=n_way, replace=False)
        # classes[i] gets local label i: the random choice order is itself the label permutation.
        classes = [pool.episode_classes[i] for i in picked]
        demo = [pool.random_segment(rng, c) for c in classes]
        demo_videos = {s.video_id for s in demo}
        target = [pool.random_segment(rng, c, exclude_videos=demo_videos) for c in classes]
        if all(s is not None for s in target):  # None only when videos carry several classes
            demo_order, target_order = rng.permutation(n_way), rng.permutation(n_way)
            return PseudoTask(
                classes=classes,
                demo=[(demo[i], int(i)) for i in demo_order],
                target=[(target[i], int(i)) for i in target_order],
            )
    raise ActivityNetDataError("could not draw a pseudo-task whose target videos differ from the demo's")


# -- episodes as tensors --------------------------------------------------------------------------
# Randomness as in lfo.data.episodes: training item i comes from default_rng((seed, 0, i)) (with
# EpochSampler, new items every epoch), evaluation episode e of repeat r from (seed, 1, r, e).
# Nothing depends on process state, so any number of DataLoader workers gives the same data.
_TRAIN_STREAM, _EVAL_STREAM = 0, 1


def _read_window(
    features: ActivityNetFeatures, segment: Segment, max_len: int | None, rng: np.random.Generator
) -> np.ndarray:
    """The segment's vectors; segments longer than ``max_len`` give a random window of that length."""
    n = features.segment_length(segment)
    if max_len is None or n <= max_len:
        return features.read(segment)
    return features.read(segment, offset=int(rng.integers(n - max_len + 1)), length=max_len)


def read_sequence(
    features: ActivityNetFeatures,
    parts: list[tuple[Segment, int]],
    rng: np.random.Generator,
    max_segment_len: int | None = None,
    task_id: int = -1,
) -> ItemSequence:
    """The segments' vectors concatenated in the given order, each row labelled by its part's label."""
    xs, ys = [], []
    for segment, label in parts:
        rows = _read_window(features, segment, max_segment_len, rng)
        xs.append(rows)
        ys.append(np.full(len(rows), label, dtype=np.int64))
    return ItemSequence(torch.from_numpy(np.concatenate(xs)), np.concatenate(ys), task_id)


class PseudoTaskDataset(torch.utils.data.Dataset):
    """Pseudo-task episodes of one segment pool, in the item layout of ``lfo.data.episodes``.

    Training (``n_repeats=None``): item ``i`` is a random episode drawn from ``(seed, 0, i)``; use
    :class:`lfo.data.episodes.EpochSampler` for new episodes every epoch. Evaluation
    (``n_repeats`` given): ``n_episodes`` fixed episodes per repeat, each repeat a different draw;
    item ``i`` is episode ``i % n_episodes`` of repeat ``i // n_episodes`` (``task_id`` = episode).
    """

    def __init__(
        self,
        features: ActivityNetFeatures,
        pool: SegmentPool,
        n_episodes: int,
        n_way: int = 5,
        max_segment_len: int | None = None,
        seed: int = 0,
        n_repeats: int | None = None,
    ):
        self.features, self.pool, self.n_way = features, pool, n_way
        self.n_episodes, self.n_repeats = n_episodes, n_repeats
        self.max_segment_len, self.seed = max_segment_len, seed
        self.global_ids = {c: i for i, c in enumerate(features.class_names())}
        if len(pool.episode_classes) < n_way:  # fail at set-up rather than in a worker
            sample_pseudo_task(pool, np.random.default_rng(0), n_way)

    def __len__(self) -> int:
        return self.n_episodes * (self.n_repeats or 1)

    def __getitem__(self, index: int) -> dict:
        # training indices grow with the epoch (EpochSampler); evaluation sets are finite, and the
        # IndexError also ends a plain `for` loop over them
        if self.n_repeats is not None and not 0 <= index < len(self):
            raise IndexError(f"episode {index} of an evaluation set of {len(self)}")
        if self.n_repeats is None:
            repeat, episode = 0, int(index)
            rng = np.random.default_rng((self.seed, _TRAIN_STREAM, episode))
        else:
            repeat, episode = divmod(int(index), self.n_episodes)
            rng = np.random.default_rng((self.seed, _EVAL_STREAM, repeat, episode))
        task = sample_pseudo_task(self.pool, rng, self.n_way)
        task_id = episode if self.n_repeats is not None else -1
        # global class ids in the sequences; make_episode maps classes[k] to local label k
        ids = [self.global_ids[c] for c in task.classes]
        demo, target = (
            read_sequence(self.features, [(s, ids[k]) for s, k in side], rng, self.max_segment_len, task_id)
            for side in (task.demo, task.target)
        )
        return make_episode(demo, target, ids, repeat)


class LabelledSequenceDataset(torch.utils.data.Dataset):
    """Classifier-baseline data: each item is ONE sequence, a batch ``{"x": (N, 500), "y": (N,)}``.

    The sequence concatenates ``segments_per_item`` random segments of random meta-train classes,
    labelled with their **global** class ids (0..C-1 in the order of ``classes``). A recurrent
    network reads the rows in time order, like a demo video, so the classifier trains on the kind
    of input it later embeds (independent random snippets, ``lfo.data.episodes.SnippetDataset``,
    would make a GRU read unrelated vectors as one sequence). The DataLoader uses
    ``batch_size=None``: the item is the batch. Item ``i`` is drawn from ``(seed, 0, i)``.
    """

    def __init__(
        self,
        features: ActivityNetFeatures,
        pool: SegmentPool,
        classes: list[str],
        n_items: int,
        segments_per_item: int = 5,
        max_segment_len: int | None = None,
        seed: int = 0,
    ):
        self.features, self.pool, self.seed = features, pool, seed
        self.class_ids = {c: i for i, c in enumerate(classes)}
        self.classes = [c for c in classes if c in pool.by_class]
        if not self.classes:
            raise ActivityNetDataError("classifier baseline: no meta-train class has a training segment")
        self.n_items, self.segments_per_item, self.max_segment_len = n_items, segments_per_item, max_segment_len

    def __len__(self) -> int:
        return self.n_items

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng((self.seed, _TRAIN_STREAM, int(index)))
        picked = [self.classes[i] for i in rng.choice(len(self.classes), size=self.segments_per_item)]
        parts = [(self.pool.random_segment(rng, c), self.class_ids[c]) for c in picked]
        sequence = read_sequence(self.features, parts, rng, self.max_segment_len)
        return {"x": sequence.values, "y": torch.from_numpy(sequence.labels)}
