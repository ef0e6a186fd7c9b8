"""The ActivityNet reader on small files written here in the official layout (REFERENCE §5)."""

from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from lfo.data.activitynet import (
    ANNOTATIONS_ENV,
    ANNOTATIONS_FILENAME,
    FEATURES_ENV,
    FEATURES_FILENAME,
    ActivityNetDataError,
    ActivityNetFeatures,
    PseudoTaskDataset,
    SegmentPool,
    resolve_paths,
    sample_pseudo_task,
    segment_rows,
    split_classes,
    time_to_index,
)
from lfo.data.activitynet_synthetic import SyntheticSpec, ensure_synthetic_activitynet, write_synthetic_activitynet

TINY_SPEC = SyntheticSpec(n_classes=10, train_videos_per_class=3, val_videos_per_class=2, max_duration_s=20.0)


def write_pair(folder: Path, videos: dict, features: dict | None = None) -> tuple[Path, Path]:
    """An annotations JSON with ``videos`` as its database and an HDF5 file with ``features``
    (youtube id -> array); by default every video gets rows whose first column is the row index."""
    folder.mkdir(parents=True, exist_ok=True)
    annotations_path, features_path = folder / ANNOTATIONS_FILENAME, folder / FEATURES_FILENAME
    annotations_path.write_text(json.dumps({"version": "VERSION 1.3", "taxonomy": [], "database": videos}))
    if features is None:
        features = {vid: indexed_rows(40) for vid in videos}
    with h5py.File(features_path, "w") as h5:
        for vid, rows in features.items():
            h5.create_group(f"v_{vid}").create_dataset("c3d_features", data=rows)
    return features_path, annotations_path


def indexed_rows(n: int) -> np.ndarray:
    rows = np.zeros((n, 500), dtype=np.float32)
    rows[:, 0] = np.arange(n)
    return rows


def entry(subset="training", duration=20.0, annotations=(("A", 0.0, 10.0),)):
    return {
        "subset": subset,
        "duration": duration,
        "resolution": "640x360",
        "url": "https://www.youtube.com/watch?v=x",
        "annotations": [{"segment": [s, e], "label": label} for label, s, e in annotations],
    }


# -- time -> index ---------------------------------------------------------------------------------
def test_time_to_index_is_floor_of_the_fraction_of_the_duration():
    assert time_to_index(0.0, 20.0, 40) == 0
    assert time_to_index(4.9, 20.0, 40) == 9  # floor(4.9 / 20 * 40) = floor(9.8)
    assert time_to_index(5.0, 20.0, 40) == 10
    assert time_to_index(20.0, 20.0, 40) == 39  # the end of the video is its last vector
    assert time_to_index(-1.0, 20.0, 40) == 0


def test_segment_rows_clip_past_the_duration_and_drop_empty_segments():
    assert segment_rows(5.0, 10.0, 20.0, 40) == (10, 20)
    assert segment_rows(15.0, 27.0, 20.0, 40) == (30, 39)  # ends after the video
    assert segment_rows(21.0, 25.0, 20.0, 40) is None  # starts after the video
    assert segment_rows(8.0, 8.0, 20.0, 40) is None


# -- the quirks of the release ---------------------------------------------------------------------
def test_videos_missing_from_the_hdf5_are_skipped_and_reported_once(tmp_path, caplog):
    videos = {f"vid{i}": entry() for i in range(5)}
    paths = write_pair(tmp_path, videos, features={f"vid{i}": indexed_rows(40) for i in range(3)})
    with caplog.at_level(logging.WARNING, logger="lfo.data.activitynet"):
        anet = ActivityNetFeatures(*paths)
    assert anet.n_missing_videos == 2
    assert {s.video_id for s in anet.segments} == {"vid0", "vid1", "vid2"}
    warnings = [r for r in caplog.records if "absent" in r.getMessage()]
    assert len(warnings) == 1 and "2 annotated videos" in warnings[0].getMessage()


def test_testing_entries_without_annotations_are_counted_not_indexed(tmp_path):
    videos = {"a": entry(), "t1": entry("testing", annotations=()), "t2": {"subset": "testing", "duration": 9.0}}
    anet = ActivityNetFeatures(*write_pair(tmp_path, videos))
    assert anet.n_unannotated_videos == 2
    assert [s.video_id for s in anet.segments] == ["a"]


def test_several_annotations_per_video_become_several_segments(tmp_path):
    videos = {"a": entry(annotations=(("A", 0.0, 5.0), ("A", 10.0, 15.0), ("B", 16.0, 30.0)))}
    anet = ActivityNetFeatures(*write_pair(tmp_path, videos))
    assert [(s.label, s.first, s.last) for s in anet.segments] == [("A", 0, 10), ("A", 20, 30), ("B", 32, 39)]
    assert anet.n_clipped_segments == 1


def test_read_returns_exactly_the_rows_of_the_segment(tmp_path):
    anet = ActivityNetFeatures(*write_pair(tmp_path, {"a": entry(annotations=(("A", 5.0, 10.0),))}))
    (segment,) = anet.segments
    rows = anet.read(segment)
    assert rows.shape == (11, 500) and rows.dtype == np.float32
    np.testing.assert_array_equal(rows[:, 0], np.arange(10, 21))
    window = anet.read(segment, offset=3, length=4)
    np.testing.assert_array_equal(window[:, 0], [13, 14, 15, 16])


def test_feature_stride_two_takes_every_other_vector(tmp_path):
    paths = write_pair(tmp_path, {"a": entry(annotations=(("A", 5.5, 10.0),))})  # rows 11..20
    anet = ActivityNetFeatures(*paths, feature_stride=2)
    (segment,) = anet.segments
    rows = anet.read(segment)
    np.testing.assert_array_equal(rows[:, 0], [10, 12, 14, 16, 18, 20])
    assert anet.segment_length(segment) == len(rows)


def test_the_open_file_handle_is_not_pickled_into_workers(tmp_path):
    anet = ActivityNetFeatures(*write_pair(tmp_path, {"a": entry()}))
    anet.read(anet.segments[0])
    clone = pickle.loads(pickle.dumps(anet))
    assert clone._file is None
    np.testing.assert_array_equal(clone.read(clone.segments[0]), anet.read(anet.segments[0]))


# -- clear errors for missing and bad files --------------------------------------------------------
def test_a_missing_file_says_which_where_to_get_it_and_how_to_configure_it(tmp_path, monkeypatch):
    monkeypatch.delenv(FEATURES_ENV, raising=False)
    monkeypatch.delenv(ANNOTATIONS_ENV, raising=False)
    _, annotations = write_pair(tmp_path, {"a": entry()})
    with pytest.raises(ActivityNetDataError) as err:
        resolve_paths(tmp_path / "nope.hdf5", annotations)
    message = str(err.value)
    assert "nope.hdf5" in message and "activity-net.org" in message
    assert "data.features_path" in message and FEATURES_ENV in message
    with pytest.raises(ActivityNetDataError, match="data.annotations_path"):
        resolve_paths(tmp_path / FEATURES_FILENAME, None)


def test_paths_fall_back_to_the_environment_variables(tmp_path, monkeypatch):
    features, annotations = write_pair(tmp_path, {"a": entry()})
    monkeypatch.setenv(FEATURES_ENV, str(features))
    monkeypatch.setenv(ANNOTATIONS_ENV, str(annotations))
    assert resolve_paths(None, None) == (features, annotations)


def test_features_given_as_the_annotations_are_named(tmp_path):
    features, _ = write_pair(tmp_path, {"a": entry()})
    with pytest.raises(ActivityNetDataError, match=rf"{FEATURES_FILENAME}: not a valid JSON file"):
        ActivityNetFeatures(features, features)


def test_a_file_that_is_not_hdf5_is_named(tmp_path):
    features, annotations = write_pair(tmp_path, {"a": entry()})
    features.write_text("not hdf5")
    with pytest.raises(ActivityNetDataError, match=r"cannot be read as an HDF5 file"):
        ActivityNetFeatures(features, annotations)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("{not json", "not a valid JSON"),
        (json.dumps({"version": "1.3"}), "'database'"),
        (json.dumps({"database": {"a": entry(duration=0)}}), r"database\['a'\]\['duration'\]"),
        (json.dumps({"database": {"a": entry(subset="train")}}), r"database\['a'\]\['subset'\]"),
        (json.dumps({"database": {"a": {**entry(), "annotations": [{"segment": [1.0]}]}}}), r"\['annotations'\]\[0\]"),
        (json.dumps({"database": {"a": {k: v for k, v in entry().items() if k != "annotations"}}}),
         r"database\['a'\]\['annotations'\]: missing"),
    ],
)
def test_bad_annotations_name_the_file_and_the_key(tmp_path, text, expected):
    features, annotations = write_pair(tmp_path, {"a": entry()})
    annotations.write_text(text)
    with pytest.raises(ActivityNetDataError, match=expected) as err:
        ActivityNetFeatures(features, annotations)
    assert ANNOTATIONS_FILENAME in str(err.value)


@pytest.mark.parametrize(
    "rows, expected",
    [
        (np.zeros((30, 128), np.float32), r"v_a/c3d_features: expected shape \(T>0, 500\), got \(30, 128\)"),
        (np.zeros((0, 500), np.float32), r"v_a/c3d_features: expected shape"),
        (np.zeros(500, np.float32), r"v_a/c3d_features: expected shape"),
        (np.zeros((30, 500), np.int32), r"v_a/c3d_features: expected floating-point"),
    ],
)
def test_bad_feature_shapes_name_the_video(tmp_path, rows, expected):
    with pytest.raises(ActivityNetDataError, match=expected):
        ActivityNetFeatures(*write_pair(tmp_path, {"a": entry()}, features={"a": rows}))


def test_a_video_group_without_the_features_dataset_is_named(tmp_path):
    features, annotations = write_pair(tmp_path, {"a": entry()}, features={})
    with h5py.File(features, "a") as h5:
        h5.create_group("v_a").create_dataset("fc7", data=np.zeros((3, 500)))
    with pytest.raises(ActivityNetDataError, match="v_a: expected a group with a 'c3d_features' dataset"):
        ActivityNetFeatures(features, annotations)


def test_non_finite_features_name_the_video_when_read(tmp_path):
    rows = indexed_rows(40)
    rows[12, 7] = np.nan
    anet = ActivityNetFeatures(*write_pair(tmp_path, {"a": entry()}, features={"a": rows}))
    with pytest.raises(ActivityNetDataError, match="v_a/c3d_features has non-finite values"):
        anet.read(anet.segments[0])


def test_files_of_different_releases_give_a_clear_error(tmp_path):
    with pytest.raises(ActivityNetDataError, match="same release"):
        ActivityNetFeatures(*write_pair(tmp_path, {"a": entry()}, features={"other": indexed_rows(5)}))


# -- class split and pseudo-tasks ------------------------------------------------------------------
def test_class_split_is_deterministic_80_20_and_disjoint():
    names = [f"class {i}" for i in range(100)]
    split = split_classes(names, 0.8, seed=3)
    assert len(split["meta_train"]) == 80 and len(split["meta_test"]) == 20
    assert not set(split["meta_train"]) & set(split["meta_test"])
    assert split == split_classes(list(reversed(names)), 0.8, seed=3)  # input order does not matter
    assert split != split_classes(names, 0.8, seed=4)
    assert len(split_classes(names, 0.8, seed=3, n_classes=50)["meta_test"]) == 10


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    anet = ActivityNetFeatures(*write_synthetic_activitynet(tmp_path_factory.mktemp("anet"), TINY_SPEC))
    pool = SegmentPool(anet.segments, anet.class_names(), ("training",))
    return anet, pool


def test_pseudo_tasks_have_five_distinct_classes_and_disjoint_demo_and_target_videos(synthetic):
    _, pool = synthetic
    rng = np.random.default_rng(0)
    for _ in range(50):
        task = sample_pseudo_task(pool, rng, n_way=5)
        assert len(set(task.classes)) == 5
        for side in (task.demo, task.target):
            assert sorted(label for _, label in side) == [0, 1, 2, 3, 4]
            assert all(segment.label == task.classes[label] for segment, label in side)
        assert not {s.video_id for s, _ in task.demo} & {s.video_id for s, _ in task.target}


def test_pseudo_task_labels_and_order_are_permuted_per_episode(synthetic):
    _, pool = synthetic
    rng = np.random.default_rng(1)
    labels_of_a_class, demo_orders = set(), set()
    for _ in range(60):
        task = sample_pseudo_task(pool, rng, n_way=5)
        if pool.episode_classes[0] in task.classes:
            labels_of_a_class.add(task.classes.index(pool.episode_classes[0]))
        demo_orders.add(tuple(label for _, label in task.demo))
    assert len(labels_of_a_class) >= 3  # one activity gets different local labels
    assert len(demo_orders) > 30  # and the segments come in many orders


def test_a_split_with_too_few_classes_is_refused(synthetic):
    anet, _ = synthetic
    small = SegmentPool(anet.segments, anet.class_names()[:3], ("training",))
    with pytest.raises(ActivityNetDataError, match="5 activities"):
        PseudoTaskDataset(anet, small, n_episodes=1)


def test_episodes_concatenate_the_segments_in_demo_order(synthetic):
    anet, pool = synthetic
    dataset = PseudoTaskDataset(anet, pool, n_episodes=4, seed=7, n_repeats=3)
    item = dataset[5]
    assert item["repeat"] == 1 and item["task_id"] == 1 and item["n_way"] == 5
    assert item["support_x"].shape == (len(item["support_y"]), 500)
    assert item["query_x"].shape == (len(item["query_y"]), 500)
    # every label is one contiguous run: the segments are concatenated, not interleaved
    changes = int((item["support_y"][1:] != item["support_y"][:-1]).sum())
    assert changes == 4
    # evaluation episodes are fixed: the same item twice, a different one for another repeat
    torch.testing.assert_close(dataset[5]["support_x"], item["support_x"])
    assert not torch.equal(dataset[1]["support_y"], item["support_y"]) or not torch.equal(
        dataset[1]["support_x"], item["support_x"]
    )


@pytest.fixture(scope="module")
def traceable(tmp_path_factory):
    """6 classes x 3 videos, one segment each (rows 10..30 of 40); feature column 0 is the row
    index and column 1 the video's number, so every episode row says where it was read."""
    videos, features, class_of = {}, {}, {}
    for c in range(6):
        for v in range(3):
            number = 3 * c + v
            videos[f"vid{number}"] = entry(duration=20.0, annotations=((f"C{c}", 5.0, 15.0),))
            rows = indexed_rows(40)
            rows[:, 1] = number
            features[f"vid{number}"], class_of[number] = rows, f"C{c}"
    anet = ActivityNetFeatures(*write_pair(tmp_path_factory.mktemp("traceable"), videos, features))
    return anet, SegmentPool(anet.segments, anet.class_names(), ("training",)), class_of


def _origins(x: torch.Tensor, y: torch.Tensor, class_of: dict) -> dict[int, tuple[int, str]]:
    """label -> (the one video its rows come from, that video's class); its rows read in order."""
    origins = {}
    for label in y.unique().tolist():
        rows = x[y == label]
        (video,) = rows[:, 1].unique().int().tolist()
        assert (rows[1:, 0] - rows[:-1, 0] == 1).all(), "a segment's rows in time order"
        assert 10 <= rows[0, 0] and rows[-1, 0] <= 30, "inside the annotated segment"
        origins[label] = video, class_of[video]
    return origins


def test_episode_rows_come_from_a_segment_of_their_labels_class(traceable):
    anet, pool, class_of = traceable
    dataset = PseudoTaskDataset(anet, pool, n_episodes=6, n_way=5, seed=3, n_repeats=2)
    for i in range(len(dataset)):
        item = dataset[i]
        demo = _origins(item["support_x"], item["support_y"], class_of)
        target = _origins(item["query_x"], item["query_y"], class_of)
        assert sorted(demo) == sorted(target) == list(range(5))
        assert len({cls for _, cls in demo.values()}) == 5  # five activities, one per local label
        for label in range(5):
            (demo_video, demo_class), (target_video, target_class) = demo[label], target[label]
            assert demo_class == target_class and demo_video != target_video, (i, label)


def test_classifier_sequences_are_labelled_by_the_class_of_the_rows(traceable):
    from lfo.data.activitynet import LabelledSequenceDataset

    anet, pool, class_of = traceable
    classes = anet.class_names()
    dataset = LabelledSequenceDataset(anet, pool, classes, n_items=5, segments_per_item=4, seed=1)
    for i in range(len(dataset)):
        item = dataset[i]
        videos = item["x"][:, 1].int()
        expected = torch.tensor([classes.index(class_of[int(v)]) for v in videos])
        assert torch.equal(item["y"], expected), i


# -- the synthetic pair ----------------------------------------------------------------------------
def test_synthetic_pair_has_exactly_the_official_layout(tmp_path):
    features, annotations = write_synthetic_activitynet(tmp_path, TINY_SPEC)
    assert (features.name, annotations.name) == (FEATURES_FILENAME, ANNOTATIONS_FILENAME)
    doc = json.loads(annotations.read_text())
    assert set(doc) == {"version", "taxonomy", "database"}
    subsets = {e["subset"] for e in doc["database"].values()}
    assert subsets == {"training", "validation", "testing"}
    for video_id, e in doc["database"].items():
        assert set(e) == {"subset", "duration", "resolution", "url", "annotations"}
        assert not video_id.startswith("v_") and len(video_id) == 11
        for ann in e["annotations"]:
            assert set(ann) == {"segment", "label"} and len(ann["segment"]) == 2
    with h5py.File(features) as h5:
        assert all(k.startswith("v_") and list(h5[k]) == ["c3d_features"] for k in h5)
        assert len(h5) == len(doc["database"]) - TINY_SPEC.n_missing_videos
    assert any(ann["segment"][1] > e["duration"] for e in doc["database"].values() for ann in e["annotations"])


def test_synthetic_features_are_class_structured(synthetic):
    anet, _ = synthetic
    by_class = {c: [anet.read(s) for s in anet.segments if s.label == c] for c in anet.class_names()}
    means = {c: np.concatenate(r)[:, :].mean(0) for c, r in by_class.items()}
    names = list(means)
    centroids = np.stack([means[c] for c in names])
    correct = total = 0
    for i, c in enumerate(names):
        rows = np.concatenate(by_class[c])
        nearest = ((rows[:, None, :] - centroids[None]) ** 2).sum(-1).argmin(1)
        correct, total = correct + int((nearest == i).sum()), total + len(rows)
    assert correct / total > 0.5  # far above the 1/10 of chance


def test_synthetic_pair_is_written_once_and_rewritten_when_the_spec_changes(tmp_path):
    features, _ = ensure_synthetic_activitynet(tmp_path, TINY_SPEC)
    written = features.stat().st_mtime_ns
    ensure_synthetic_activitynet(tmp_path, TINY_SPEC)
    assert features.stat().st_mtime_ns == written
    ensure_synthetic_activitynet(tmp_path, SyntheticSpec(**{**TINY_SPEC.__dict__, "seed": 1}))
    assert features.stat().st_mtime_ns != written
    assert not list(tmp_path.glob(".*.tmp"))



def test_an_interrupted_rewrite_is_not_taken_for_the_old_spec(tmp_path, monkeypatch):
    import lfo.data.activitynet_synthetic as synthetic

    ensure_synthetic_activitynet(tmp_path, TINY_SPEC)
    new_spec = SyntheticSpec(**{**TINY_SPEC.__dict__, "seed": 1})

    def stopped(out_dir, spec):
        raise KeyboardInterrupt  # halfway through writing the new spec's pair

    monkeypatch.setattr(synthetic, "write_synthetic_activitynet", stopped)
    with pytest.raises(KeyboardInterrupt):
        ensure_synthetic_activitynet(tmp_path, new_spec)
    monkeypatch.undo()
    # the old spec's stamp is gone with the old pair's claim: asked again, the old spec is rewritten
    assert not (tmp_path / synthetic.STAMP_FILENAME).exists()
    features, _ = ensure_synthetic_activitynet(tmp_path, TINY_SPEC)
    assert (tmp_path / synthetic.STAMP_FILENAME).is_file() and features.is_file()
    assert not list(tmp_path.glob(".*.tmp"))
