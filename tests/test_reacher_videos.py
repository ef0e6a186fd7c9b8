"""Reacher video datasets: presets, generation, the HDF5 store and its failure modes."""

import json
import shutil

import h5py
import numpy as np
import pytest

from lfo.data import reacher_videos
from lfo.data.reacher_videos import (
    PRESETS,
    DatasetFileError,
    Video,
    VideoStore,
    choose_tasks,
    dataset_path,
    ensure_dataset,
    generate_dataset,
    resolve_config,
    split_plans,
)

# Two tasks of preset A, 2 training videos each and 1 unseen-task video per task: 6 videos.
TINY = {"preset": "A", "n_tasks": 2, "videos_per_task": 2, "unseen_videos_per_task": 1}


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("videos")
    path = ensure_dataset(TINY, data_dir, n_workers=2, progress=False)
    return VideoStore(path)


def test_round_trip_keeps_every_field(tiny_store):
    assert tiny_store.splits == ["train", "test_unseen"]
    tasks = tiny_store.tasks("train")
    assert len(tasks) == 2 and all(len(t) == 2 and set(t) <= {0, 1, 2, 3} for t in tasks.values())
    assert set(tiny_store.tasks("test_unseen")[0]) <= {4, 5, 6, 7}
    videos = tiny_store.load("train")
    assert len(videos) == 4 == tiny_store.n_videos("train")
    assert sorted(v.task_id for v in videos) == [0, 0, 1, 1]
    for video in videos:
        assert isinstance(video, Video)
        T = len(video)
        assert video.frames.shape == (T, 64, 64, 3) and video.frames.dtype == np.uint8
        assert video.labels.shape == (T,) and video.labels.dtype == np.int64
        assert video.states.shape == (T, 14) and video.states.dtype == np.float32
        assert video.actions.shape == (T, 2) and video.actions.dtype == np.float32
        assert sorted(video.goal_sequence) == list(tasks[video.task_id])
        assert set(video.goal_sequence) <= set(video.colors) and len(video.colors) == 4
        # Labels: the goals in the order reached, each for more than 50 frames, under 500 in all.
        change = np.flatnonzero(np.diff(video.labels)) + 1
        runs = np.diff(np.concatenate([[0], change, [T]]))
        assert list(video.labels[np.concatenate([[0], change])]) == list(video.goal_sequence)
        assert runs.min() > 50 and T < 500
        assert np.abs(video.actions).max() <= 1.0
    # Videos of one task differ (start pose, target placement).
    assert not np.array_equal(videos[0].states[0], videos[1].states[0])
    manifest = tiny_store.manifest
    assert manifest["preset"] == "A" and manifest["seed"] == 0
    assert manifest["generator_version"] == reacher_videos.GENERATOR_VERSION
    assert manifest["splits"]["train"]["n_videos"] == 4 and manifest["splits"]["test_unseen"]["n_videos"] == 2
    assert manifest["splits"]["train"]["n_frames"] == sum(len(v) for v in videos)
    assert manifest["config"] == resolve_config(TINY)


def test_frames_show_the_goal_colours(tiny_store):
    from lfo.envs.colors import PALETTE

    video = tiny_store.load("train")[0]
    frame = video.frames[0].reshape(-1, 3).astype(float)
    for colour_id in video.colors:
        # The target's lit top is close to its palette colour.
        target = PALETTE[colour_id] * 255
        assert np.min(np.linalg.norm(frame - target, axis=1)) < 60, colour_id


def test_each_label_run_ends_with_the_fingertip_at_the_target_of_that_colour(tiny_store):
    # states: joint angles (2), joint speeds (2), fingertip x, y, then each target's x, y
    for video in tiny_store.load("train") + tiny_store.load("test_unseen"):
        ends = np.flatnonzero(np.diff(np.append(video.labels, -1)))
        for end in ends:
            state = video.states[end]
            fingertip, targets = state[4:6], state[6:].reshape(-1, 2)
            distances = np.linalg.norm(targets - fingertip, axis=1)
            goal = list(video.colors).index(int(video.labels[end]))
            assert distances.argmin() == goal and distances[goal] < 0.05, (video.labels[end], distances)


def test_generation_does_not_depend_on_the_number_of_workers(tmp_path):
    config = {"preset": "A", "n_tasks": 1, "videos_per_task": 3, "unseen_videos_per_task": 0}
    one = generate_dataset(config, tmp_path / "one.h5", n_workers=1, progress=False)
    two = generate_dataset(config, tmp_path / "two.h5", n_workers=2, progress=False)
    assert one["splits"] == two["splits"]
    for a, b in zip(VideoStore(tmp_path / "one.h5").load("train"), VideoStore(tmp_path / "two.h5").load("train")):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.goal_sequence, b.goal_sequence)


def test_reuses_the_file_until_the_config_changes(tiny_store, monkeypatch):
    data_dir = tiny_store.path.parent
    mtime = tiny_store.path.stat().st_mtime_ns

    def must_not_generate(*args, **kwargs):
        raise AssertionError("regenerated although the config did not change")

    monkeypatch.setattr(reacher_videos, "generate_dataset", must_not_generate)
    assert ensure_dataset(dict(TINY), data_dir) == tiny_store.path
    assert tiny_store.path.stat().st_mtime_ns == mtime
    changed = {**TINY, "seed": 1}
    assert dataset_path(changed, data_dir) != tiny_store.path
    with pytest.raises(AssertionError, match="regenerated"):
        ensure_dataset(changed, data_dir)


def test_interrupted_write_leaves_no_valid_looking_file(tmp_path, monkeypatch):
    calls = {"n": 0}
    original_append = reacher_videos._SplitWriter.append

    def append_then_interrupt(self, video):
        original_append(self, video)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(reacher_videos._SplitWriter, "append", append_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(TINY, tmp_path, n_workers=1, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the final name nor the temporary file

    # A process killed before it can clean up leaves its temporary file: it must not look valid.
    calls["n"] = 0
    monkeypatch.setattr(reacher_videos.Path, "unlink", lambda self, missing_ok=False: None)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(TINY, tmp_path, n_workers=1, progress=False)
    leftovers = list(tmp_path.iterdir())
    assert len(leftovers) == 1 and not dataset_path(TINY, tmp_path).exists()
    with pytest.raises(DatasetFileError, match="incomplete"):
        VideoStore(leftovers[0])


def _copy(store, tmp_path, name="copy.h5"):
    path = tmp_path / name
    shutil.copy(store.path, path)
    return path


def test_corrupt_truncated_and_foreign_files_fail_clearly(tiny_store, tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(DatasetFileError, match="notes.h5.*not a readable HDF5"):
        VideoStore(text)

    truncated = _copy(tiny_store, tmp_path, "truncated.h5")
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetFileError, match="truncated.h5"):
        VideoStore(truncated).load("train")

    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("frames", data=np.zeros((2, 64, 64, 3), np.uint8))
    with pytest.raises(DatasetFileError, match="foreign.h5.*lfo_format"):
        VideoStore(foreign)

    old = _copy(tiny_store, tmp_path, "old.h5")
    with h5py.File(old, "a") as f:
        f.attrs["format_version"] = 0
    with pytest.raises(DatasetFileError, match="old.h5.*format_version 0"):
        VideoStore(old)

    missing = _copy(tiny_store, tmp_path, "missing.h5")
    with h5py.File(missing, "a") as f:
        del f["train"]["labels"]
    with pytest.raises(DatasetFileError, match="missing.h5.*'train'.*'labels'"):
        VideoStore(missing)

    short = _copy(tiny_store, tmp_path, "short.h5")
    with h5py.File(short, "a") as f:
        f["train"]["frames"].resize(5, axis=0)
    with pytest.raises(DatasetFileError, match="short.h5.*manifest says"):
        VideoStore(short)

    with pytest.raises(DatasetFileError, match="no such video store"):
        VideoStore(tmp_path / "absent.h5")
    with pytest.raises(KeyError, match="test_bad_policy"):
        tiny_store.load("test_bad_policy")


def test_ensure_dataset_refuses_a_file_made_from_another_config(tiny_store, tmp_path):
    other = {**TINY, "seed": 5}
    shutil.copy(tiny_store.path, dataset_path(other, tmp_path))
    with pytest.raises(DatasetFileError, match="another config"):
        ensure_dataset(other, tmp_path)


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="unknown reacher dataset keys.*videos_per_tsk"):
        resolve_config({"preset": "A", "videos_per_tsk": 3})
    with pytest.raises(ValueError, match="videos_per_task=-1"):
        resolve_config({"preset": "A", "videos_per_task": -1})
    with pytest.raises(ValueError, match="n_shown"):
        resolve_config({"preset": "A", "task_length": 3, "n_shown": 2})
    with pytest.raises(ValueError, match="n_tasks"):
        resolve_config({"preset": "A", "n_tasks": 7})
    with pytest.raises(ValueError, match="unknown reacher preset"):
        resolve_config({"preset": "Z"})
    # the unseen-task test over a colour training shows would not be unseen
    with pytest.raises(ValueError, match=r"unseen_colors=\[2, 3, 4, 5\].*\[2, 3\] are in colors"):
        resolve_config({"preset": "A", "unseen_colors": [2, 3, 4, 5]})


def test_presets_have_the_papers_counts():
    counts = {name: {p["split"]: (len(p["tasks"]), p["videos_per_task"], p["n_joints"], p["expert"])
                     for p in split_plans(resolve_config({"preset": name}))} for name in PRESETS}
    assert counts["A"] == {"train": (6, 100, 2, "pd"), "test_unseen": (6, 100, 2, "pd")}
    assert counts["B"] == {"train": (20, 40, 2, "pd"), "test_unseen": (20, 40, 2, "pd")}
    assert counts["C"] == {"train": (180, 3, 2, "pd"), "test_unseen": (180, 3, 2, "pd"),
                           "test_bad_policy": (6, 20, 2, "underdamped"), "test_three_joint": (6, 20, 3, "pd")}
    assert len(set(PRESETS["C"]["colors"]) | set(PRESETS["C"]["unseen_colors"])) == 72


def test_task_subsets_use_every_colour_equally():
    tasks = choose_tasks(list(range(36)), 2, 180, np.random.default_rng(0))
    assert len(set(tasks)) == 180
    uses = np.bincount(np.concatenate(tasks), minlength=36)
    assert uses.min() == uses.max() == 10
    assert choose_tasks([0, 1, 2, 3], 2, None, np.random.default_rng(0)) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def test_manifest_is_json_in_the_file(tiny_store):
    with h5py.File(tiny_store.path, "r") as f:
        manifest = json.loads(f.attrs["manifest"])
        assert f.attrs["lfo_format"] == "lfo.reacher_videos" and bool(f.attrs["complete"])
        assert f["train"]["frames"].compression == "lzf" and f["train"]["frames"].chunks[0] > 1
    assert manifest == tiny_store.manifest


def test_command_line_finds_the_existing_dataset(tiny_store, capsys):
    overrides = [f"{key}={json.dumps(value)}" for key, value in TINY.items() if key != "preset"]
    reacher_videos.main(["--preset", "A", "--data-dir", str(tiny_store.path.parent)]
                        + [arg for item in overrides for arg in ("--set", item)])
    out = capsys.readouterr().out
    assert str(tiny_store.path) in out and '"n_videos": 4' in out
