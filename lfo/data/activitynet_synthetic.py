"""A synthetic ActivityNet file pair in exactly the official layout (REFERENCE §5).

Used by tests, the demo, CI and the loader benchmark, since the real files cannot be downloaded
on the build machines. The features are class-structured: every activity has its own mean
vector, rows outside any annotated segment follow a shared background mean, every video adds a
small nuisance offset, and every row adds Gaussian noise. So the activities can be told apart,
but not from a single snippet with certainty.

Like the real release, the pair contains ``testing`` entries without annotations (present in the
HDF5 file), annotated videos that are absent from the HDF5 file, and segments that run past the
video's duration. The reader (``lfo.data.activitynet``) treats it exactly as the real files.
"""

from __future__ import annotations

import json
import os
import string
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

from lfo.data.activitynet import (
    ANNOTATIONS_FILENAME,
    FEATURE_DIM,
    FEATURES_FILENAME,
    FEATURES_KEY,
    segment_rows,
)

_ID_CHARS = np.array(list(string.ascii_letters + string.digits + "-_"))
# clips of 16 frames every 8 frames at ~30 fps: 30 / 8 feature vectors per second
VECTORS_PER_SECOND = 30 / 8
STAMP_FILENAME = "synthetic_config.json"


@dataclass(frozen=True)
class SyntheticSpec:
    """What to generate. The defaults make a pair of ~15 MB that a test or demo reads in seconds."""

    n_classes: int = 25  # 80 % meta-train = 20, meta-test = 5: one 5-way task
    train_videos_per_class: int = 8
    val_videos_per_class: int = 3
    n_testing_videos: int = 4  # entries without annotations
    n_missing_videos: int = 2  # annotated in the JSON, absent from the HDF5 file
    min_duration_s: float = 12.0
    max_duration_s: float = 40.0
    class_scale: float = 0.2  # spread of the class means per dimension (nearest demo snippet: ~40 % right)
    video_offset_scale: float = 0.3
    noise_scale: float = 1.0
    # Draw row noise as random windows of one shared pool of this many rows (much faster for
    # files of many GB); None draws fresh noise for every row.
    noise_pool_rows: int | None = None
    seed: int = 0


def _youtube_ids(rng: np.random.Generator, n: int) -> list[str]:
    ids: set[str] = set()
    while len(ids) < n:
        ids.update("".join(row) for row in _ID_CHARS[rng.integers(len(_ID_CHARS), size=(n - len(ids), 11))])
    ordered = sorted(ids)  # a set's order changes between interpreters; the draw must not
    return [ordered[i] for i in rng.permutation(len(ordered))]


def class_names(n_classes: int) -> list[str]:
    return [f"Synthetic activity {i:03d}" for i in range(n_classes)]


def _taxonomy(names: list[str]) -> list[dict]:
    root = {"nodeId": 0, "nodeName": "Root", "parentId": None, "parentName": None}
    return [root] + [
        {"nodeId": i + 1, "nodeName": n, "parentId": 0, "parentName": "Root"} for i, n in enumerate(names)
    ]


def _annotations(rng: np.random.Generator, duration: float, label: str) -> list[dict]:
    """One or two segments of one activity, like most ActivityNet videos."""
    n_segments = 1 + int(rng.random() < 0.4)
    bounds = np.sort(rng.uniform(0.0, duration, size=2 * n_segments))
    segments = []
    for start, end in bounds.reshape(-1, 2):
        if end - start < 2.0:  # keep every segment at least a few vectors long
            start, end = max(0.0, start - 1.0), min(duration, end + 1.0)
        segments.append({"segment": [round(float(start), 2), round(float(end), 2)], "label": label})
    return segments


class _RowNoise:
    def __init__(self, rng: np.random.Generator, spec: SyntheticSpec):
        self.rng, self.scale = rng, spec.noise_scale
        self.pool = None
        if spec.noise_pool_rows:
            self.pool = rng.standard_normal((spec.noise_pool_rows, FEATURE_DIM), dtype=np.float32) * self.scale

    def __call__(self, n: int) -> np.ndarray:
        if self.pool is None:
            return self.rng.standard_normal((n, FEATURE_DIM), dtype=np.float32) * self.scale
        start = int(self.rng.integers(len(self.pool)))
        return np.take(self.pool, np.arange(start, start + n), axis=0, mode="wrap")


def write_synthetic_activitynet(out_dir: str | os.PathLike, spec: SyntheticSpec = SyntheticSpec()) -> tuple[Path, Path]:
    """Write ``sub_activitynet_v1-3.c3d.hdf5`` and ``activity_net.v1-3.min.json`` into ``out_dir``.

    Both are written under temporary names and renamed at the end, so an interrupted run leaves
    nothing that looks complete. Returns (features_path, annotations_path).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    names = class_names(spec.n_classes)
    class_means = rng.standard_normal((spec.n_classes, FEATURE_DIM), dtype=np.float32) * spec.class_scale
    background = rng.standard_normal(FEATURE_DIM, dtype=np.float32) * spec.class_scale
    noise = _RowNoise(rng, spec)

    n_per_class = spec.train_videos_per_class + spec.val_videos_per_class
    n_annotated = spec.n_classes * n_per_class
    ids = _youtube_ids(rng, n_annotated + spec.n_testing_videos)
    missing = set(rng.choice(n_annotated, size=spec.n_missing_videos, replace=False).tolist())
    database: dict[str, dict] = {}

    from lfo.runs import atomic_file  # hydra and lightning load with it; writing is rare

    features_path, annotations_path = out_dir / FEATURES_FILENAME, out_dir / ANNOTATIONS_FILENAME
    # temporary files of their own (two processes may write the same pair at once), renamed into
    # place only once both are whole
    with atomic_file(features_path) as tmp_features, atomic_file(annotations_path) as tmp_annotations:
        with h5py.File(tmp_features, "w") as h5:
            for i, video_id in enumerate(ids):
                duration = round(float(rng.uniform(spec.min_duration_s, spec.max_duration_s)), 2)
                n_rows = max(2, int(duration * VECTORS_PER_SECOND))
                rows = np.broadcast_to(background, (n_rows, FEATURE_DIM)).copy()
                if i < n_annotated:
                    label_id, rank = divmod(i, n_per_class)
                    subset = "training" if rank < spec.train_videos_per_class else "validation"
                    annotations = _annotations(rng, duration, names[label_id])
                    for ann in annotations:
                        first, last = segment_rows(*ann["segment"], duration, n_rows)
                        rows[first : last + 1] = class_means[label_id]
                    if rank == 0:  # the release has segments that end after the video does
                        annotations[-1]["segment"][1] = round(duration + 3.5, 2)
                else:
                    subset, annotations = "testing", []
                database[video_id] = {
                    "subset": subset,
                    "duration": duration,
                    "resolution": "640x360",
                    "url": f"https://www.youtube.com/watch?v={video_id}",
                    "annotations": annotations,
                }
                if i in missing:
                    continue
                rows += rng.standard_normal(FEATURE_DIM, dtype=np.float32) * spec.video_offset_scale
                rows += noise(n_rows)
                h5.create_group(f"v_{video_id}").create_dataset(FEATURES_KEY, data=rows)
        annotations_doc = {"version": "VERSION 1.3", "taxonomy": _taxonomy(names), "database": database}
        tmp_annotations.write_text(json.dumps(annotations_doc))
    return features_path, annotations_path


def ensure_synthetic_activitynet(
    out_dir: str | os.PathLike, spec: SyntheticSpec = SyntheticSpec()
) -> tuple[Path, Path]:
    """The synthetic pair in ``out_dir``, written once; rewritten only when ``spec`` changed."""
    out_dir = Path(out_dir)
    stamp = out_dir / STAMP_FILENAME
    features_path, annotations_path = out_dir / FEATURES_FILENAME, out_dir / ANNOTATIONS_FILENAME
    wanted = json.dumps(asdict(spec), sort_keys=True)
    if features_path.is_file() and annotations_path.is_file() and stamp.is_file() and stamp.read_text() == wanted:
        return features_path, annotations_path
    from lfo.runs import atomic_write_text

    # gone first: a rewrite stopped halfway (one file new, one old) must not pass for the old spec's pair
    stamp.unlink(missing_ok=True)
    write_synthetic_activitynet(out_dir, spec)
    atomic_write_text(stamp, wanted)
    return features_path, annotations_path
