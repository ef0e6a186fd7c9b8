"""Snippet windows, episode sampling, the evaluation protocol's pairs and collation."""

import itertools

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lfo.data.episodes import (
    EpisodeDataset,
    EpochSampler,
    EvaluationDataset,
    ItemSequence,
    SnippetDataset,
    SnippetVideo,
    collate_episodes,
    collate_snippets,
    evaluation_pairs,
    extract_snippets,
    local_labels,
    make_episode,
    snippet_windows,
    task_classes_of,
)


def synthetic_video(task_id, segment_labels, segment_lengths, rng, size=8):
    """Frames filled with a colour per label plus the frame index in the blue channel."""
    frame_labels = np.repeat(segment_labels, segment_lengths)
    frames = np.zeros((len(frame_labels), size, size, 3), dtype=np.uint8)
    frames[..., 0] = (np.asarray(frame_labels) * 40 % 256)[:, None, None]
    frames[..., 1] = rng.integers(0, 256)
    frames[..., 2] = (np.arange(len(frame_labels)) % 256)[:, None, None]
    return SnippetVideo.from_frames(frames, frame_labels, task_id)


def synthetic_videos(n_tasks=3, per_task=4, seed=0):
    """Task t shows classes (2t, 2t + 1) in a random order with random subtask lengths."""
    rng = np.random.default_rng(seed)
    videos = []
    for task in range(n_tasks):
        for _ in range(per_task):
            order = rng.permutation([2 * task, 2 * task + 1])
            videos.append(synthetic_video(task, order, rng.integers(40, 80, size=2), rng))
    return videos


def test_snippet_windows_hand_case():
    labels = np.array([0] * 20 + [1] * 20)  # windows start at 0, 8, 16, 24
    starts, window_labels = snippet_windows(labels, 16, 8)
    assert starts.tolist() == [0, 24] and window_labels.tolist() == [0, 1]
    starts, window_labels = snippet_windows(labels, 16, 8, drop_mixed=False)
    # middle frames 8, 16, 24, 32
    assert starts.tolist() == [0, 8, 16, 24] and window_labels.tolist() == [0, 0, 1, 1]
    assert snippet_windows(labels[:10], 16, 8)[0].size == 0
    with pytest.raises(ValueError, match="stride"):
        snippet_windows(labels, 16, 0)


def test_extract_snippets_layout():
    frames = np.zeros((40, 4, 5, 3), dtype=np.uint8)
    frames[..., 2] = np.arange(40)[:, None, None]
    snippets = extract_snippets(frames, np.array([0, 24]), 16)
    assert snippets.shape == (2, 3, 16, 4, 5) and snippets.dtype == torch.uint8
    assert snippets[1, 2, :, 0, 0].tolist() == list(range(24, 40))
    assert (snippets[:, :2] == 0).all()


def test_local_labels_and_episode():
    assert local_labels(np.array([5, 7, 9, 5]), (7, 5)).tolist() == [1, 0, -1, 1]
    videos = synthetic_videos(1, 2)
    episode = make_episode(videos[0], videos[1], (1, 0), repeat=2)
    assert episode["support_x"].shape[1:] == (3, 16, 8, 8)
    assert episode["n_way"] == 2 and episode["repeat"] == 2
    assert episode["query_y"].tolist() == (1 - videos[1].labels).tolist()


def test_episode_sampling_properties():
    videos = synthetic_videos(n_tasks=3, per_task=4)
    dataset = EpisodeDataset(videos, episodes_per_epoch=300, seed=1)
    episodes = [dataset[i] for i in range(300)]
    for e in episodes:
        # demo and target come from the episode's task: every label maps into 0..K-1
        assert e["n_way"] == 2 and e["support_y"].min() >= 0 and e["query_y"].min() >= 0
    counts = np.bincount([e["task_id"] for e in episodes], minlength=3)
    assert counts.min() > 60  # uniform over tasks: ~100 each
    # the class permutation varies: each colour (red channel = global class) gets both local labels
    local_of_colour = {}
    for e in episodes:
        for colour, label in zip(e["support_x"][:, 0, 0, 0, 0].tolist(), e["support_y"].tolist()):
            local_of_colour.setdefault(colour, set()).add(label)
    assert len(local_of_colour) == 6 and all(labels == {0, 1} for labels in local_of_colour.values())


def test_episode_demo_and_target_are_distinct_videos():
    videos = synthetic_videos(n_tasks=2, per_task=2)
    dataset = EpisodeDataset(videos, episodes_per_epoch=50, seed=0)
    for i in range(50):
        e = dataset[i]
        # the green channel identifies a video (constant per video, random across videos)
        assert e["support_x"][0, 1, 0, 0, 0] != e["query_x"][0, 1, 0, 0, 0]


def test_episode_sampling_is_deterministic_and_epochs_differ():
    videos = synthetic_videos()
    a, b = EpisodeDataset(videos, 10, seed=3), EpisodeDataset(videos, 10, seed=3)
    for i in range(10):
        assert torch.equal(a[i]["query_x"], b[i]["query_x"]) and torch.equal(a[i]["support_y"], b[i]["support_y"])
    other_seed = EpisodeDataset(videos, 10, seed=4)
    assert any(not torch.equal(a[i]["query_x"], other_seed[i]["query_x"]) for i in range(10))
    sampler = EpochSampler(10)
    epoch0 = list(sampler)
    sampler.set_epoch(1)
    assert list(sampler) == list(range(10, 20)) and epoch0 == list(range(10))


def test_episodes_identical_with_dataloader_workers():
    videos = synthetic_videos()
    dataset = EpisodeDataset(videos, 8, seed=0)

    def batches(workers):
        loader = DataLoader(dataset, batch_size=4, sampler=EpochSampler(8), num_workers=workers, collate_fn=collate_episodes)
        return list(loader)

    for single, parallel in zip(batches(0), batches(2)):
        for key in ("support_x", "query_y", "task_id"):
            assert torch.equal(single[key], parallel[key])


def test_too_few_videos_for_episodes():
    with pytest.raises(ValueError, match="at least 2 videos"):
        EpisodeDataset(synthetic_videos(2, 1), 5)


def test_evaluation_pairs_protocol():
    videos = synthetic_videos(n_tasks=2, per_task=4)
    big = [synthetic_video(5, [10, 11], [40, 40], np.random.default_rng(i)) for i in range(12)]  # 132 pairs
    videos = videos + big
    pairs = evaluation_pairs(videos, repeats=3, max_pairs_per_task=100, seed=0)
    for repeat in range(3):
        mine = [p for p in pairs if p.repeat == repeat]
        per_task = {t: [(p.demo, p.target) for p in mine if p.task_id == t] for t in (0, 1, 5)}
        assert len(per_task[0]) == 12 and len(per_task[1]) == 12  # all 4 * 3 ordered pairs
        assert set(per_task[0]) == set(itertools.permutations(range(4), 2))
        assert len(per_task[5]) == 100 and len(set(per_task[5])) == 100
        assert all(videos[d].task_id == videos[t].task_id and d != t for d, t in per_task[5])
    draws = [{(p.demo, p.target) for p in pairs if p.repeat == r and p.task_id == 5} for r in range(3)]
    assert draws[0] != draws[1]  # each repeat draws its own 100 of the 132 pairs
    assert pairs == evaluation_pairs(videos, repeats=3, max_pairs_per_task=100, seed=0)
    assert pairs != evaluation_pairs(videos, repeats=3, max_pairs_per_task=100, seed=1)
    orders = {p.class_order for p in pairs if p.task_id == 5}
    assert orders == {(10, 11), (11, 10)}


def test_evaluation_dataset_carries_repeat():
    videos = synthetic_videos(n_tasks=1, per_task=3)
    pairs = evaluation_pairs(videos, repeats=2, max_pairs_per_task=100)
    dataset = EvaluationDataset(videos, pairs)
    assert len(dataset) == 12
    batch = collate_episodes([dataset[i] for i in range(len(dataset))])
    assert batch["repeat"].tolist() == [0] * 6 + [1] * 6
    assert batch["support_video"].tolist() == [p.demo for p in pairs]
    assert batch["query_video"].tolist() == [p.target for p in pairs]


def test_collate_pads_and_masks():
    videos = synthetic_videos(n_tasks=1, per_task=2)
    rng = np.random.default_rng(0)
    short = synthetic_video(0, [0, 1], [16, 16], rng)  # one snippet per subtask
    episodes = [make_episode(videos[0], short, (0, 1)), make_episode(short, videos[1], (1, 0))]
    batch = collate_episodes(episodes)
    ns = [len(videos[0]), len(short)]
    assert batch["support_x"].shape == (2, max(ns), 3, 16, 8, 8) and batch["support_x"].dtype == torch.float32
    assert batch["support_mask"].sum(1).tolist() == ns
    assert batch["query_mask"][0].sum() == 2 and (batch["query_y"][0, 2:] == -1).all()
    assert float(batch["support_x"].max()) <= 1.0 and float(batch["support_x"].min()) >= 0.0
    assert (batch["support_x"][1, 2:] == 0).all()
    assert batch["n_way"] == 2 and batch["task_id"].tolist() == [0, 0] and batch["repeat"].tolist() == [0, 0]
    assert collate_episodes(episodes, as_float=False)["query_x"].dtype == torch.uint8
    three_way = dict(episodes[0], n_way=3)
    with pytest.raises(ValueError, match="n_way"):
        collate_episodes([episodes[0], three_way])


def test_feature_sequences_share_the_machinery():
    rng = np.random.default_rng(0)
    seqs = [ItemSequence(torch.randn(n, 500), rng.integers(0, 3, n), task_id=0) for n in (7, 9, 5)]
    assert task_classes_of(seqs) == {0: (0, 1, 2)}
    pairs = evaluation_pairs(seqs, repeats=3, max_pairs_per_task=4)
    batch = collate_episodes([EvaluationDataset(seqs, pairs)[i] for i in range(4)])
    assert batch["support_x"].shape[0] == 4 and batch["support_x"].shape[2:] == (500,)
    assert batch["n_way"] == 3


def test_snippet_dataset_global_labels():
    videos = synthetic_videos(n_tasks=2, per_task=2)
    dataset = SnippetDataset(videos, classes=[3, 2, 1, 0])
    total = sum(len(v) for v in videos)
    assert len(dataset) == total
    x, y = dataset[0]
    assert x.shape == (3, 16, 8, 8)
    assert y == 3 - int(videos[0].labels[0])
    batch = collate_snippets([dataset[i] for i in range(5)])
    assert batch["x"].shape == (5, 3, 16, 8, 8) and batch["y"].dtype == torch.long
    with pytest.raises(ValueError, match="not among the classes"):
        SnippetDataset(videos, classes=[0, 1])


def test_dihedral_gives_the_eight_symmetries_and_keeps_labels():
    from lfo.data.episodes import dihedral

    image = torch.arange(9).reshape(1, 3, 3)
    variants = {tuple(dihedral(image, k).flatten().tolist()) for k in range(8)}
    assert len(variants) == 8  # all distinct
    assert torch.equal(dihedral(image, 0), image)
    assert torch.equal(dihedral(dihedral(image, 1), 3), image)


def test_augmented_episodes_change_pixels_not_labels():
    from lfo.data.episodes import EpisodeDataset, SnippetVideo

    rng = np.random.default_rng(0)
    videos = [
        SnippetVideo.from_frames(rng.integers(0, 255, (40, 8, 8, 3), dtype=np.uint8), np.repeat([3, 5], 20), task_id=0)
        for _ in range(3)
    ]
    plain = EpisodeDataset(videos, episodes_per_epoch=8, seed=1)
    augmented = EpisodeDataset(videos, episodes_per_epoch=8, seed=1, augment=True)
    changed = 0
    for i in range(8):
        a, b = plain[i], augmented[i]
        assert torch.equal(a["support_y"], b["support_y"]) and torch.equal(a["query_y"], b["query_y"])
        assert sorted(a["query_x"].flatten().tolist()) == sorted(b["query_x"].flatten().tolist())
        changed += not torch.equal(a["query_x"], b["query_x"])
    assert changed >= 5
    assert torch.equal(augmented[2]["support_x"], augmented[2]["support_x"])  # deterministic


def test_hue_rotation_turns_colours_about_the_grey_axis():
    from lfo.data.episodes import hue_rotation

    pixels = torch.tensor([[255, 0, 0], [229, 229, 229], [0, 72, 108]], dtype=torch.uint8).T  # (C=3, 3 pixels)
    assert torch.equal(hue_rotation(pixels, 120.0, channel_dim=0)[:, 0], torch.tensor([0, 255, 0], dtype=torch.uint8))
    assert torch.equal(hue_rotation(pixels, 240.0, channel_dim=0)[:, 0], torch.tensor([0, 0, 255], dtype=torch.uint8))
    turned = hue_rotation(pixels, 77.0, channel_dim=0)
    assert torch.equal(turned[:, 1], pixels[:, 1])  # grey stays
    assert not torch.equal(turned[:, 2], pixels[:, 2])
    assert torch.equal(hue_rotation(pixels, 0.0, channel_dim=0), pixels)
    assert torch.equal(hue_rotation(pixels, 360.0, channel_dim=0), pixels)


def _episode_colours(rgb, n_episodes: int, **colour_options) -> list[tuple[int, ...]]:
    """Episodes of one-colour videos with a colour augmentation: checks that labels are those of
    the plain episodes, that demo and target got the same colour, and that the draw is
    deterministic; returns each episode's colour."""
    from lfo.data.episodes import EpisodeDataset, SnippetVideo

    frames = np.zeros((40, 8, 8, 3), dtype=np.uint8)
    frames[...] = np.asarray(rgb, dtype=np.uint8)
    videos = [SnippetVideo.from_frames(frames, np.repeat([3, 5], 20), task_id=0) for _ in range(3)]
    plain = EpisodeDataset(videos, episodes_per_epoch=n_episodes, seed=1, augment=True)
    augmented = EpisodeDataset(videos, episodes_per_epoch=n_episodes, seed=1, augment=True, **colour_options)
    colours = []
    for i in range(n_episodes):
        a, b = plain[i], augmented[i]
        assert torch.equal(a["support_y"], b["support_y"]) and torch.equal(a["query_y"], b["query_y"])
        demo_colour, target_colour = b["support_x"][0, :, 0, 0, 0], b["query_x"][0, :, 0, 0, 0]
        assert torch.equal(demo_colour, target_colour)  # one draw per episode
        colours.append(tuple(demo_colour.tolist()))
    assert torch.equal(augmented[2]["query_x"], augmented[2]["query_x"])  # deterministic
    return colours


def test_hue_shifted_episodes_turn_demo_and_target_alike_and_keep_labels():
    assert len(set(_episode_colours((255, 0, 0), 8, hue_shift=True))) == 8  # a new angle each episode


def test_channel_permuted_episodes_reorder_demo_and_target_alike_and_keep_labels():
    colours = _episode_colours((255, 170, 0), 24, channel_permute=True)
    assert all(sorted(colour) == [0, 170, 255] for colour in colours)  # the same values, reordered
    assert len(set(colours)) == 6  # every order of the channels turns up


def test_hue_augment_refuses_the_classifier_s_colour_labels():
    from lfo.data.reacher_datamodule import ReacherDataModule

    with pytest.raises(ValueError, match="data.hue_augment.*train_sampling=episodes"):
        ReacherDataModule(data_dir="unused", preset="a", train_sampling="snippets", hue_augment=True)


def test_channel_permuted_snippets_take_the_label_of_the_colour_they_then_show():
    from lfo.data.episodes import CHANNEL_ORDERS, SnippetDataset, SnippetVideo

    orange = np.zeros((32, 8, 8, 3), dtype=np.uint8)
    orange[..., 0], orange[..., 1] = 255, 170
    grey = np.full((32, 8, 8, 3), 90, dtype=np.uint8)
    videos = [SnippetVideo.from_frames(orange, np.full(32, 7), task_id=0), SnippetVideo.from_frames(grey, np.full(32, 9), task_id=0)]
    # orange: a new class per order; grey: the same class under every order
    table = np.array([[0, 1, 2, 3, 4, 5], [6, 6, 6, 6, 6, 6]])
    dataset = SnippetDataset(videos, classes=[7, 9], seed=3, permuted_labels=table)
    seen = set()
    for i in range(60):
        item, label = dataset[i]
        rgb = tuple(int(v) for v in item[:, 0, 0, 0])
        if dataset.targets[i % len(dataset)] == 1:
            assert rgb == (90, 90, 90) and label == 6
        else:
            order = CHANNEL_ORDERS.index(tuple((255, 170, 0).index(v) for v in rgb))
            assert label == table[0, order]
            seen.add(label)
    assert seen == set(range(6))
    with pytest.raises(ValueError, match="permuted_labels: expected shape"):
        SnippetDataset(videos, classes=[7, 9], permuted_labels=table[:, :3])


def test_random_color_mixing_stays_near_the_identity_and_checks_its_strength():
    from lfo.data.episodes import mix_colors, random_color_mixing

    rng = np.random.default_rng(0)
    for _ in range(20):
        matrix = random_color_mixing(rng, 0.4)
        diagonal = np.diag(matrix)
        off = matrix[~np.eye(3, dtype=bool)]
        assert ((diagonal >= 0.6) & (diagonal <= 1.0)).all() and ((off >= 0.0) & (off <= 0.2)).all()
    assert np.array_equal(random_color_mixing(rng, 0.0), np.eye(3))
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="colour mixing strength"):
            random_color_mixing(rng, bad)
    pixels = torch.tensor([[255, 0, 0], [10, 20, 30]], dtype=torch.uint8).T  # (C=3, 2 pixels)
    assert torch.equal(mix_colors(pixels, np.eye(3), channel_dim=0), pixels)
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 2.0]])
    assert mix_colors(pixels, swap, channel_dim=0)[:, 1].tolist() == [20, 10, 60]


def test_color_mixed_episodes_mix_demo_and_target_alike_and_keep_labels():
    from lfo.data.episodes import SnippetDataset, SnippetVideo

    colours = _episode_colours((255, 170, 0), 8, color_mix=0.5)
    assert all(colour[2] > 0 for colour in colours)  # blue, 0 in the video, takes some of red and green
    assert len(set(colours)) == 8
    orange = np.zeros((40, 8, 8, 3), dtype=np.uint8)
    orange[..., 0], orange[..., 1] = 255, 170
    videos = [SnippetVideo.from_frames(orange, np.repeat([3, 5], 20), task_id=0) for _ in range(3)]
    # snippets: each its own matrix, the label unchanged
    snippets = SnippetDataset(videos, classes=[3, 5], seed=2, color_mix=0.2)
    items = [snippets[i] for i in range(6)]
    assert [label for _, label in items] == [int(snippets.targets[i]) for i in range(6)]
    assert len({tuple(x[:, 0, 0, 0].tolist()) for x, _ in items}) == 6


def test_color_mix_is_checked_by_the_datamodule():
    from lfo.data.reacher_datamodule import ReacherDataModule

    for bad in (1.0, -0.5, True):
        with pytest.raises(ValueError, match="data.color_mix: expected a number in"):
            ReacherDataModule(data_dir="unused", preset="a", color_mix=bad)
