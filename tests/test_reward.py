"""Reward learning: g, clips, the reward module and DataModule, the learned reward's sign."""

from __future__ import annotations

from dataclasses import dataclass, field

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
import numpy as np
import pytest
import torch

from lfo.data import clips as C
from lfo.data.reward_datamodule import RewardClipDataModule
from lfo.errors import LfoInputError
from lfo.models.components.reward_net import (EMBEDDERS, KeypointEmbedder, LearnedReward, TimeOrderEnsemble,
                                              TimeOrderNet, frames_to_input)
from lfo.models.reward_module import RewardPairwiseModule




@dataclass
class FakeVideo:
    """The fields of lfo.data.reacher_videos.Video that reward learning reads."""

    frames: np.ndarray
    labels: np.ndarray
    goal_sequence: tuple
    colors: tuple = (10, 11)
    states: np.ndarray = field(default_factory=lambda: np.zeros((1, 12), np.float32))
    actions: np.ndarray = field(default_factory=lambda: np.zeros((1, 2), np.float32))
    task_id: int = 0


def moving_square_video(rng: np.random.Generator, lengths=(60, 60), colors=(10, 11)) -> FakeVideo:
    """Subtask 0: a red square slides left to right; subtask 1: a blue square slides top to bottom."""
    frames, labels = [], []
    for k, (length, color) in enumerate(zip(lengths, colors)):
        offset = rng.integers(0, 8)
        for t in range(length):
            frame = np.zeros((64, 64, 3), np.uint8)
            p = int(4 + (52 - offset) * t / (length - 1)) + offset // 2
            q = int(rng.integers(10, 40))
            if k == 0:
                frame[q : q + 12, p : p + 8, 0] = 255
            else:
                frame[p : p + 8, q : q + 12, 2] = 255
            frames.append(frame)
            labels.append(color)
    n = len(frames)
    return FakeVideo(np.stack(frames), np.array(labels), tuple(colors),
                     states=np.zeros((n, 12), np.float32), actions=np.zeros((n, 2), np.float32))


# ---- g and the reward module -----------------------------------------------------------------------
def test_time_order_net_shapes_and_frame_conversion():
    net = TimeOrderNet()
    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8)
    x = frames_to_input(frames, "cpu")
    assert x.shape == (5, 3, 64, 64) and 0.0 <= x.min() and x.max() <= 1.0
    assert torch.allclose(x[1, 2], frames[1, :, :, 2].float() / 255)
    assert net(x, x.flip(0)).shape == (5,)
    assert net.embed(x).shape == (5, 32)
    with pytest.raises(ValueError, match="H, W, 3"):
        frames_to_input(torch.zeros(2, 3, 64, 64, dtype=torch.uint8), "cpu")


def test_learned_reward_is_the_difference_of_g_along_the_sequence():
    reward = LearnedReward(TimeOrderNet(), scale=2.0)
    frames = torch.randint(0, 256, (2, 6, 64, 64, 3), dtype=torch.uint8)
    rewards = reward(frames)
    assert rewards.shape == (2, 5)
    # R_t = g(o_0, o_{t+1}) - g(o_0, o_t)
    anchors = reward.embed_frames(frames[:, 0])
    g3 = 2.0 * reward.net.order_logit(anchors, reward.embed_frames(frames[:, 3]))
    g4 = 2.0 * reward.net.order_logit(anchors, reward.embed_frames(frames[:, 4]))
    assert torch.allclose(rewards[:, 3], g4 - g3, atol=1e-5)
    step = reward.step_rewards(anchors, reward.embed_frames(frames[:, 3]), reward.embed_frames(frames[:, 4]))
    assert torch.allclose(step, rewards[:, 3], atol=1e-5)
    assert torch.allclose(reward.cumulative_reward(frames)[:, 1:].diff(dim=1), rewards[:, 1:], atol=1e-5)
    assert not reward.training and not any(p.requires_grad for p in reward.parameters())
    reward.train()
    assert not reward.net.training  # stays in inference mode: BatchNorm uses running statistics


def test_difference_head_is_antisymmetric_and_its_reward_ignores_the_first_frame():
    torch.manual_seed(0)
    net = TimeOrderNet(order_head="difference")
    net.eval()
    a, b = torch.rand(4, 3, 64, 64), torch.rand(4, 3, 64, 64)
    assert torch.allclose(net(a, b), -net(b, a), atol=1e-5)
    assert torch.allclose(net(a, a), torch.zeros(4), atol=1e-6)
    reward = LearnedReward(net)
    frames = torch.randint(0, 256, (1, 6, 64, 64, 3), dtype=torch.uint8)
    other_start = frames.clone()
    other_start[:, 0] = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    # R_t = h(o_{t+1}) - h(o_t): the episode's first frame only shifts the potential
    assert torch.allclose(reward(frames)[:, 1:], reward(other_start)[:, 1:], atol=1e-4)
    with pytest.raises(ValueError, match="order_head"):
        TimeOrderNet(order_head="sum")


def test_ensemble_trains_each_member_and_rewards_with_their_mean(tmp_path):
    torch.manual_seed(0)
    members = [TimeOrderNet(order_head="difference") for _ in range(3)]
    ensemble = TimeOrderEnsemble(members)
    ensemble.eval()
    frames = torch.randint(0, 256, (1, 5, 64, 64, 3), dtype=torch.uint8)
    mean_reward = torch.stack([LearnedReward(m)(frames) for m in members]).mean(0)
    assert torch.allclose(LearnedReward(ensemble)(frames), mean_reward, atol=1e-4)
    # the module: each member gets its own gradient, the members start apart
    rng = np.random.default_rng(0)
    videos = [moving_square_video(rng) for _ in range(6)]
    L.seed_everything(0)
    module = RewardPairwiseModule(n_subtasks=2, ensemble=2)
    first, second = module.nets[0].members
    assert not torch.equal(first.order_head[0].weight, second.order_head[0].weight)
    before = [p.detach().clone() for p in second.parameters()]
    trainer = L.Trainer(max_steps=3, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=_datamodule(videos))
    assert any(not torch.equal(a, b) for a, b in zip(before, second.parameters()))
    # each member's gradient is that of its own loss (over N), not of a loss on the mean logit
    module.zero_grad()
    datamodule = _datamodule(videos)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    module.train()
    module._pair_losses(batch)[0][0].backward()
    frames = frames_to_input(batch["frames"], "cpu")
    own = torch.nn.functional.binary_cross_entropy_with_logits(first(frames[:, 0, 0], frames[:, 0, 1]), batch["label"][:, 0]) / 2
    expected = torch.autograd.grad(own, first.order_head[0].weight)[0]
    assert torch.allclose(first.order_head[0].weight.grad, expected, atol=1e-6)
    assert module.reward(1)(torch.from_numpy(videos[0].frames[:4])[None]).shape == (1, 3)
    with pytest.raises(ValueError, match="model.ensemble"):
        RewardPairwiseModule(ensemble=0)


def test_potential_reward_is_the_score_of_the_next_frame_against_the_goal():
    torch.manual_seed(0)
    net = TimeOrderNet(order_head="difference")
    frames = torch.randint(0, 256, (2, 5, 64, 64, 3), dtype=torch.uint8)
    goal = frames[0, 2]
    reward = LearnedReward(net, scale=3.0, form="potential", goal_frame=goal)
    h = net.order_head(reward.embed_frames(frames)).squeeze(-1)  # per-frame score
    h_goal = net.order_head(reward.embed_frames(goal[None])).squeeze(-1)
    assert torch.allclose(reward(frames), 3.0 * (h[:, 1:] - h_goal), atol=1e-4)
    assert reward(frames)[0, 1].abs() < 1e-4  # the step that lands on the goal frame
    assert torch.allclose(reward.cumulative_reward(frames)[:, 1:], reward(frames).cumsum(1), atol=1e-4)
    with pytest.raises(ValueError, match="order_head=difference"):
        LearnedReward(TimeOrderNet(), form="potential", goal_frame=goal)
    with pytest.raises(ValueError, match="goal frame"):
        LearnedReward(net, form="potential")
    with pytest.raises(ValueError, match="order_head=difference"):
        RewardPairwiseModule(reward_form="potential")


def _datamodule(videos, **kwargs) -> RewardClipDataModule:
    defaults = dict(videos=videos, n_subtasks=2, min_clip_length=33, train_pairs_per_epoch=320, val_pairs=64,
                    batch_size=32, seed=0)
    return RewardClipDataModule(**{**defaults, **kwargs})


def test_training_pairs_are_fresh_each_epoch_and_resume_mid_epoch_where_they_stopped():
    from types import SimpleNamespace

    from torch.utils.data import DistributedSampler

    rng = np.random.default_rng(0)
    datamodule = _datamodule([moving_square_video(rng) for _ in range(10)], train_pairs_per_epoch=96)
    datamodule.setup("fit")
    sampler = datamodule.train_dataloader().sampler
    # a DistributedSampler of the epoch's pairs, which Lightning does not replace under DDP (it would
    # shuffle the whole dataset in one), and whose length is the epoch's
    assert isinstance(sampler, DistributedSampler) and len(sampler) == len(datamodule.train_dataloader().dataset) == 96
    epoch0 = list(sampler)
    sampler.set_epoch(1)
    assert set(list(sampler)).isdisjoint(epoch0)
    # resumed after 2 of the epoch's 3 steps of 32: the epoch's last 32 pairs
    progress = SimpleNamespace(current=SimpleNamespace(completed=2))
    datamodule.trainer = SimpleNamespace(fit_loop=SimpleNamespace(epoch_loop=SimpleNamespace(batch_progress=progress)),
                                         world_size=1)
    assert list(datamodule.train_dataloader().sampler)[:32] == epoch0[64:]


@pytest.mark.parametrize("order_head, embedder", [("concat", "paper"), ("difference", "paper"),
                                                  ("difference", "keypoints")])
def test_g_learns_the_order_of_a_synthetic_monotone_sequence(tmp_path, order_head, embedder):
    rng = np.random.default_rng(0)
    videos = [moving_square_video(rng) for _ in range(10)]
    L.seed_everything(0)
    datamodule = _datamodule(videos)
    module = RewardPairwiseModule(n_subtasks=2, order_head=order_head, embedder=embedder)
    assert isinstance(module.nets[0].embedder, EMBEDDERS[embedder])
    trainer = L.Trainer(max_steps=120, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=datamodule)
    trainer.validate(module, datamodule=datamodule, verbose=False)
    metrics = trainer.callback_metrics
    assert metrics["val/pair_acc"] > 0.9
    assert metrics["val/spearman_own"] > 0.9
    assert "val/spearman_other" in metrics and "val/spearman_own_subtask_1" in metrics
    # the module kept the task for the RL side, and a reward copy works on frames
    assert module.task_info["subtask_colors"] == [10, 11]
    segment = videos[datamodule.val_videos[0]]
    rewards = module.reward(0)(torch.from_numpy(segment.frames[:60])[None])
    assert rewards.sum() > 0


def test_untrained_g_does_not_order_the_sequence():
    # the metric above can fail: a random g gives no consistent order on held-out segments
    rng = np.random.default_rng(1)
    videos = [moving_square_video(rng) for _ in range(10)]
    datamodule = _datamodule(videos)
    datamodule.setup()
    module = RewardPairwiseModule(n_subtasks=2).eval()
    values = []
    with torch.no_grad():
        for segment in C.SegmentDataset([v.frames for v in videos], datamodule.quality_segments):
            module._segment_quality(segment)
    values = module._quality["own"][0] + module._quality["own"][1]
    assert abs(np.mean(values)) < 0.9


def test_checkpoint_keeps_task_and_loads_weights_only(tmp_path):
    rng = np.random.default_rng(2)
    videos = [moving_square_video(rng) for _ in range(6)]
    trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path, limit_val_batches=1)
    module = RewardPairwiseModule(n_subtasks=2)
    trainer.fit(module, datamodule=_datamodule(videos))
    path = tmp_path / "reward.ckpt"
    trainer.save_checkpoint(path)
    loaded = RewardPairwiseModule.load_from_checkpoint(path, weights_only=True)
    assert loaded.task_info["subtask_colors"] == [10, 11]
    assert torch.equal(loaded.task_info["demo_labels"], torch.as_tensor(videos[0].labels))
    for a, b in zip(module.parameters(), loaded.parameters()):
        assert torch.equal(a, b)


def test_subtask_count_mismatch_is_a_clear_error(tmp_path):
    rng = np.random.default_rng(3)
    videos = [moving_square_video(rng) for _ in range(6)]
    trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    with pytest.raises(ValueError, match="n_subtasks=3"):
        trainer.fit(RewardPairwiseModule(n_subtasks=3), datamodule=_datamodule(videos))
    with pytest.raises(ValueError, match="subtask 2 not in this reward model"):
        RewardPairwiseModule(n_subtasks=2).reward(2)


# ---- clips -------------------------------------------------------------------------------------------
def test_true_ranges_and_snippet_clips():
    assert C.true_ranges(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]
    assert C.true_ranges(np.zeros(3, bool)) == []
    # snippets 16 frames every 8: snippets 0,1 -> subtask 0 (frames 0..23), 3 -> subtask 1 (24..39), 2 -> none
    clips = C.snippet_clips(7, np.array([0, 0, -1, 1]), n_frames=40, n_subtasks=2)
    assert clips == [C.Clip(7, 0, 0, 24), C.Clip(7, 1, 24, 40)]
    # only the end at a predicted boundary moves; the video's last frame stays; emptied clips go
    assert C.trim_boundary_ends(clips, n_frames=40, trim=10) == [C.Clip(7, 0, 0, 14), C.Clip(7, 1, 24, 40)]
    assert C.trim_boundary_ends(clips, n_frames=40, trim=24) == [C.Clip(7, 1, 24, 40)]
    assert C.trim_boundary_ends(clips, n_frames=40, trim=0) == clips


def test_boundaries_snap_to_where_the_arm_sets_off_again():
    # an arm that moves, rests from frame 30 to 49, and moves again from frame 50 on
    frames = np.zeros((80, 8, 8, 3), np.uint8)
    for t in range(80):
        x = min(t, 30) + max(0, t - 49)
        frames[t, (x // 8) % 8, x % 8] = 255
    motion = C.frame_motion(frames)
    assert motion.shape == (80,) and motion[35:50].max() == 0 and motion[50] > 0
    assert C.motion_onset(motion, 60, window=12) == 50  # a localizer boundary 10 frames late
    assert C.motion_onset(motion, 44, window=12) == 50  # and one 6 frames early
    assert C.motion_onset(motion, 60, window=4) != 50  # out of reach
    clips = [C.Clip(3, 0, 0, 60), C.Clip(3, 1, 60, 80)]
    assert C.snap_boundaries(clips, motion, window=12) == [C.Clip(3, 0, 0, 50), C.Clip(3, 1, 50, 80)]
    assert C.snap_boundaries(clips, motion, window=0) == clips
    # snap, then trim: snippets 0-5 labelled 0 cover frames 0-55 (6 late), snippets 6-7 labelled 1 from 48
    labels = np.array([0] * 6 + [1] * 2)
    snapped = C.localized_clips(3, labels, 80, 2, boundary_trim=4, boundary_snap=16, frames=frames)
    assert snapped[0] == C.Clip(3, 0, 0, 46) and snapped[1].start == 50
    with pytest.raises(ValueError, match="frame motion"):
        C.localized_clips(3, labels, 80, 2, boundary_snap=16)


def test_clip_sources_and_short_clips_dropped():
    rng = np.random.default_rng(4)
    videos = [moving_square_video(rng, lengths=(60, 30)) for _ in range(3)]
    gt = C.gt_clips(videos, [0, 1], subtask_colors=[10, 11])
    assert [(c.video, c.subtask, c.start, c.end) for c in gt[:2]] == [(0, 0, 0, 60), (0, 1, 60, 90)]
    kept = C.drop_short(gt, 33)  # the 30-frame clips go
    assert {c.subtask for c in kept} == {0}
    whole = C.unsegmented_clips(videos, [2], n_subtasks=2)
    assert whole == [C.Clip(2, 0, 0, 90), C.Clip(2, 1, 0, 90)]


def test_split_is_by_video_and_keeps_the_demo_in_training():
    rng = np.random.default_rng(0)
    train, val = C.split_videos(range(10), 0.2, rng, keep_in_train=[3])
    assert len(val) == 2 and 3 in train and not set(train) & set(val)
    assert sorted(train + val) == list(range(10))


def test_pairs_are_distinct_frames_of_one_clip_labelled_by_order():
    frames = [np.arange(100, dtype=np.uint8)[:, None, None, None].repeat(2, 1).repeat(2, 2).repeat(3, 3)]
    grouped = [[C.Clip(0, 0, 10, 50)], [C.Clip(0, 1, 60, 100)]]
    dataset = C.FramePairDataset(frames, grouped, length=200, seed=0)
    for i in range(200):
        item = dataset[i]
        assert item["frames"].shape == (2, 2, 2, 2, 3)
        for k, (low, high) in enumerate([(10, 50), (60, 100)]):
            t, t_other = int(item["frames"][k, 0, 0, 0, 0]), int(item["frames"][k, 1, 0, 0, 0])
            assert low <= t < high and low <= t_other < high and t != t_other
            assert item["label"][k] == float(t < t_other)
    assert torch.equal(dataset[5]["frames"], dataset[5]["frames"])  # an index is a reproducible draw
    labels = torch.stack([dataset[i]["label"] for i in range(200)])
    assert 0.3 < labels.mean() < 0.7


def test_off_demo_pairs_put_a_rendered_frame_before_a_clip_end():
    frames = [np.arange(100, dtype=np.uint8)[:, None, None, None].repeat(2, 1).repeat(2, 2).repeat(3, 3)]
    grouped = [[C.Clip(0, 0, 10, 50)], [C.Clip(0, 1, 60, 100)]]
    off_demo = np.full((5, 2, 2, 3), 200, dtype=np.uint8)  # a value no clip frame has
    dataset = C.FramePairDataset(frames, grouped, length=400, seed=0, off_demo_frames=off_demo,
                                 off_demo_fraction=0.5)
    counts = 0
    for i in range(400):
        item = dataset[i]
        for k, (low, high) in enumerate([(10, 50), (60, 100)]):
            first, second = int(item["frames"][k, 0, 0, 0, 0]), int(item["frames"][k, 1, 0, 0, 0])
            if 200 in (first, second):
                counts += 1
                goal = second if first == 200 else first
                assert high - 4 <= goal < high  # the last 10% of the 40-frame clip
                assert item["label"][k] == float(first == 200)
            else:
                assert item["label"][k] == float(first < second)
    assert 0.4 < counts / 800 < 0.6
    # without off-demo frames the draws are the paper's pairs, unchanged
    plain = C.FramePairDataset(frames, grouped, length=10, seed=0)
    unused = C.FramePairDataset(frames, grouped, length=10, seed=0, off_demo_frames=off_demo, off_demo_fraction=0.0)
    assert all(torch.equal(plain[i]["frames"], unused[i]["frames"]) for i in range(10))
    with pytest.raises(ValueError, match="off_demo_frames"):
        C.FramePairDataset(frames, grouped, length=10, off_demo_fraction=0.3)


def test_near_pairs_are_close_distinct_frames_of_one_clip():
    frames = [np.arange(100, dtype=np.uint8)[:, None, None, None].repeat(2, 1).repeat(2, 2).repeat(3, 3)]
    grouped = [[C.Clip(0, 0, 10, 50)], [C.Clip(0, 1, 60, 63)]]  # a 3-frame clip: gaps beyond it are cut
    dataset = C.FramePairDataset(frames, grouped, length=300, seed=0, near_pair_fraction=1.0, near_pair_gap=5)
    gaps = []
    for i in range(300):
        item = dataset[i]
        for k, (low, high) in enumerate([(10, 50), (60, 63)]):
            t, t_other = int(item["frames"][k, 0, 0, 0, 0]), int(item["frames"][k, 1, 0, 0, 0])
            assert low <= t < high and low <= t_other < high and 1 <= abs(t - t_other) <= 5
            assert item["label"][k] == float(t < t_other)
            gaps.append(abs(t - t_other)) if k == 0 else None
    assert set(gaps) == {1, 2, 3, 4, 5}
    labels = torch.stack([dataset[i]["label"] for i in range(300)])
    assert 0.35 < labels.mean() < 0.65
    with pytest.raises(ValueError, match="near pairs"):
        C.FramePairDataset(frames, grouped, length=3, near_pair_fraction=0.5, near_pair_gap=0)


def test_off_demo_frames_show_the_task_scene_at_random_poses():
    from lfo.data.reward_datamodule import render_off_demo_frames

    task = {"task_colors": [3, 7], "subtask_colors": [7, 3], "n_joints": 2}
    frames = render_off_demo_frames(task, 6, seed=0)
    assert frames.shape == (6, 64, 64, 3) and frames.dtype == np.uint8
    assert len({f.tobytes() for f in frames}) == 6
    assert np.array_equal(frames, render_off_demo_frames(task, 6, seed=0))


def test_datamodule_renders_off_demo_frames_for_training_pairs_only():
    videos = [moving_square_video(np.random.default_rng(i)) for i in range(5)]
    datamodule = _datamodule(videos, off_demo_frames=8, off_demo_fraction=0.5)
    datamodule.setup("fit")
    assert datamodule.off_demo.shape == (8, 64, 64, 3)
    assert datamodule.train_dataloader().dataset.off_demo_fraction == 0.5
    assert all(getattr(loader.dataset, "off_demo_fraction", 0.0) == 0.0 for loader in datamodule.val_dataloader())
    with pytest.raises(ValueError, match="off_demo_frames"):
        _datamodule(videos, off_demo_frames=-1)


def test_task_keeps_the_demo_goal_frames_and_the_module_builds_potential_rewards():
    videos = [moving_square_video(np.random.default_rng(i)) for i in range(5)]
    datamodule = _datamodule(videos)
    datamodule.setup("fit")
    demo = videos[0]
    goals = datamodule.task_info["demo_goal_frames"]
    for k, color in enumerate(datamodule.task_info["subtask_colors"]):
        last = np.flatnonzero(np.asarray(demo.labels) == color)[-1]
        assert np.array_equal(goals[k].numpy(), demo.frames[last])
    module = RewardPairwiseModule(n_subtasks=2, order_head="difference", reward_form="potential")
    module.task_info = datamodule.task_info
    reward = module.reward(1)
    assert reward.form == "potential"
    assert reward(torch.from_numpy(goals[1].numpy()[None, None]).expand(1, 2, -1, -1, -1)).abs().max() < 1e-4


def test_spearman():
    assert C.spearman(torch.arange(10.0)).item() == pytest.approx(1.0)
    assert C.spearman(-torch.arange(10.0) ** 2).item() == pytest.approx(-1.0)
    # ties share their average rank: a constant series scores 0, not +1 by time order
    assert C.spearman(torch.zeros(10)).item() == 0.0
    tied = C.spearman(torch.tensor([0.0, 1.0, 1.0, 2.0])).item()  # ranks 0, 1.5, 1.5, 3 against 0..3
    assert tied == pytest.approx(np.corrcoef([0, 1.5, 1.5, 3], [0, 1, 2, 3])[0, 1]) and tied < 1.0


def test_too_few_clips_is_a_clear_error_before_training():
    rng = np.random.default_rng(5)
    videos = [moving_square_video(rng, lengths=(60, 20)) for _ in range(6)]
    with pytest.raises(ValueError, match=r"subtask\(s\) \[1\] have \[0\] usable clips"):
        _datamodule(videos).setup()
    with pytest.raises(ValueError, match="min_clips=2"):
        _datamodule(videos, clip_source="single_demo", min_clips=2).setup()


def test_single_demo_with_a_pair_metric_monitor_is_a_clear_error_before_training(tmp_path):
    """single_demo has no held-out clips, so val/pair_acc is never logged: a checkpoint monitored on
    it would fail at the first validation, after training started."""
    rng = np.random.default_rng(6)
    videos = [moving_square_video(rng) for _ in range(10)]

    def fit(monitor):
        checkpoint = ModelCheckpoint(dirpath=tmp_path / str(monitor), monitor=monitor, mode="max")
        trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=False, callbacks=[checkpoint], limit_val_batches=1,
                            enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
        module = RewardPairwiseModule(n_subtasks=2, figure=False)
        trainer.fit(module, datamodule=_datamodule(videos, clip_source="single_demo", demo_index=4))
        return module

    with pytest.raises(ValueError, match="monitor=val/pair_acc is never logged: data.clip_source=single_demo"):
        fit("val/pair_acc")
    assert fit(None).global_step == 2  # the final weights, as experiment=table2 sets it
    assert fit("val/spearman_own").global_step == 2


def test_datamodule_sources_and_bad_config():
    rng = np.random.default_rng(6)
    videos = [moving_square_video(rng) for _ in range(10)]
    single = _datamodule(videos, clip_source="single_demo", demo_index=4)
    single.setup()
    assert all(c.video == 4 for group in single.train_clips for c in group)
    assert len(single.val_dataloader()) == 1  # only the held-out segments
    whole = _datamodule(videos, clip_source="unsegmented")
    whole.setup()
    assert all(c.length == 120 for group in whole.train_clips for c in group)
    gt = _datamodule(videos)
    gt.setup()
    batch = next(iter(gt.train_dataloader()))
    assert batch["frames"].shape == (32, 2, 2, 64, 64, 3) and batch["frames"].dtype == torch.uint8
    assert not set(gt.train_videos) & set(gt.val_videos)
    assert {c.video for c in gt.quality_segments} <= set(gt.val_videos)
    with pytest.raises(ValueError, match="clip_source"):
        _datamodule(videos, clip_source="oracle")
    with pytest.raises(ValueError, match="localizer_ckpt"):
        _datamodule(videos, clip_source="localizer")
    with pytest.raises(LfoInputError, match="n_subtasks=3"):
        _datamodule(videos, n_subtasks=3).setup()


# ---- clips from a localizer checkpoint ------------------------------------------------------------------
def _save_module(module: L.LightningModule, path, class_path: str):
    """A checkpoint as train.py writes it (weights, hyper-parameters, the module's class)."""
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__, "lfo_module_class": class_path}, path)
    return path


def test_localizer_checkpoint_labels_every_target_snippet(tmp_path):
    from lfo.data.reward_datamodule import localize_videos
    from lfo.models.meta_localizer_module import MetaLocalizer

    torch.manual_seed(0)
    ckpt = _save_module(MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, inner_steps=1), tmp_path / "loc.ckpt",
                        "lfo.models.meta_localizer_module.MetaLocalizer")
    rng = np.random.default_rng(7)
    demo, target = moving_square_video(rng), moving_square_video(rng, lengths=(50, 70))
    n_snippets = (120 - 16) // 8 + 1
    labels = {}
    for decoding in ("argmax", "model", "segments"):
        (localized,) = localize_videos(ckpt, demo, [target], subtask_colors=[10, 11], decoding=decoding)
        assert localized.labels.shape == (n_snippets,) and set(localized.labels.tolist()) <= {-1, 0, 1}
        assert np.log(0.5) - 1e-6 <= localized.confidence <= 0.0  # mean log-probability of the best of 2 or more
        labels[decoding] = localized.labels
    assert sorted(set(labels["segments"].tolist())) == [0, 1]  # segments: each subtask once
    assert not np.array_equal(labels["segments"], labels["argmax"])
    # "model" is the checkpoint's own decoding: segments, where the checkpoint says so
    segments = _save_module(MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, inner_steps=1, decoding="segments"),
                            tmp_path / "segments.ckpt", "lfo.models.meta_localizer_module.MetaLocalizer")
    (stored,) = localize_videos(segments, demo, [target], subtask_colors=[10, 11], decoding="model")
    (named,) = localize_videos(segments, demo, [target], subtask_colors=[10, 11], decoding="segments")
    (plain,) = localize_videos(segments, demo, [target], subtask_colors=[10, 11], decoding="argmax")
    np.testing.assert_array_equal(stored.labels, named.labels)
    assert not np.array_equal(stored.labels, plain.labels)
    with pytest.raises(ValueError, match="localizer_decoding"):
        localize_videos(ckpt, demo, [target], subtask_colors=[10, 11], decoding="beam")
    # a demo step shorter than one snippet leaves the adaptation without that class
    short = moving_square_video(rng, lengths=(12, 108))
    with pytest.raises(LfoInputError, match=r"subtask\(s\) \[0\] \(colours \[10\]\) hold no whole 16-frame snippet at stride 8"):
        localize_videos(ckpt, short, [target], subtask_colors=[10, 11])
    # a decoding chosen at test time is not in the checkpoint: "model" cannot mean it, a named one can
    auto = _save_module(MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, inner_steps=1, decoding="auto"),
                        tmp_path / "auto.ckpt", "lfo.models.meta_localizer_module.MetaLocalizer")
    with pytest.raises(ValueError, match=r"data.localizer_decoding=model .*auto.ckpt.*decoding is 'auto'"):
        localize_videos(auto, demo, [target], subtask_colors=[10, 11], decoding="model")
    (localized,) = localize_videos(auto, demo, [target], subtask_colors=[10, 11], decoding="segments")
    assert sorted(set(localized.labels.tolist())) == [0, 1]


def test_classifier_checkpoint_localizes_by_the_nearest_demo_snippet(tmp_path):
    """A classifier baseline serves as data.localizer_ckpt whatever its head's size: every target
    snippet takes the label of its nearest demo snippet, so the demo's own snippets get their labels
    back (the demo's adaptation set leaves out the snippets that straddle a step boundary)."""
    from lfo.data.episodes import SnippetVideo
    from lfo.data.reward_datamodule import localize_videos
    from lfo.models.classifier_module import ClassifierLocalizer

    torch.manual_seed(0)
    ckpt = _save_module(ClassifierLocalizer({"name": "cnn3d", "n_way": 5}), tmp_path / "classifier.ckpt",
                        "lfo.models.classifier_module.ClassifierLocalizer")
    rng = np.random.default_rng(3)
    demo, target = moving_square_video(rng), moving_square_video(rng, lengths=(40, 80))
    own, other = localize_videos(ckpt, demo, [demo, target], subtask_colors=[10, 11])
    support = SnippetVideo.from_frames(demo.frames, np.where(demo.labels == 10, 0, 1), task_id=0)
    np.testing.assert_array_equal(own.labels[support.starts // 8], support.labels)
    assert other.labels.shape == ((120 - 16) // 8 + 1,) and set(other.labels.tolist()) <= {0, 1}
    assert own.confidence > other.confidence  # distance 0 to itself: the surest possible


def test_wrong_localizer_checkpoints_are_clear_errors_before_training(tmp_path):
    from lfo.models.meta_localizer_module import MetaLocalizer

    rng = np.random.default_rng(8)
    videos = [moving_square_video(rng) for _ in range(6)]
    three_steps = _save_module(MetaLocalizer(net={"name": "cnn3d", "n_way": 3}), tmp_path / "three.ckpt",
                               "lfo.models.meta_localizer_module.MetaLocalizer")
    reward = _save_module(RewardPairwiseModule(), tmp_path / "reward.ckpt",
                          "lfo.models.reward_module.RewardPairwiseModule")
    with pytest.raises(ValueError, match="a localizer for 3-step tasks, but the task has 2 subtasks"):
        _datamodule(videos, clip_source="localizer", localizer_ckpt=str(three_steps)).setup()
    with pytest.raises(LfoInputError, match=r"data.localizer_ckpt=.*reward.ckpt: a RewardPairwiseModule checkpoint, "
                                            r"expected MetaLocalizer or ClassifierLocalizer"):
        _datamodule(videos, clip_source="localizer", localizer_ckpt=str(reward)).setup()
    with pytest.raises(LfoInputError, match=r"^data.localizer_ckpt=.*missing.ckpt: no such checkpoint file"):
        _datamodule(videos, clip_source="localizer", localizer_ckpt=str(tmp_path / "missing.ckpt")).setup()


def test_localizer_source_uses_the_demo_segments_and_the_predicted_snippets(monkeypatch):
    import lfo.data.reward_datamodule as reward_data

    rng = np.random.default_rng(9)
    videos = [moving_square_video(rng) for _ in range(10)]

    def perfect_localizer(ckpt, demo, targets, subtask_colors, decoding="argmax"):
        # every snippet of frames 0..63 -> subtask 0, every later one -> subtask 1; the confidence
        # falls with the video's length, so the shortest videos are the surest
        return [reward_data.Localization(np.where(np.arange((len(v.frames) - 16) // 8 + 1) * 8 + 16 <= 64, 0, 1),
                                         confidence=-float(len(v.frames))) for v in targets]

    monkeypatch.setattr(reward_data, "localize_videos", perfect_localizer)
    datamodule = _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", demo_index=2)
    datamodule.setup()
    demo_clips = [c for group in datamodule.train_clips for c in group if c.video == 2]
    assert [(c.start, c.end) for c in demo_clips] == [(0, 60), (60, 120)]  # the demo's own segments
    others = [c for c in datamodule.train_clips[0] if c.video != 2]
    assert others and all((c.start, c.end) == (0, 64) for c in others)

    # keep half: the clips of the shorter half of the localized training videos, and the demo's
    videos = [moving_square_video(rng, lengths=(60, 60 + 4 * i)) for i in range(10)]
    halved = _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", demo_index=2,
                         localizer_keep_fraction=0.5)
    halved.setup()
    localized = sorted(v for v in halved.train_videos if v != 2)
    kept = {c.video for group in halved.train_clips for c in group} - {2}
    assert kept == set(localized[: -(-len(localized) // 2)])
    trimmed = _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", demo_index=2,
                          localizer_boundary_trim=8)
    trimmed.setup()
    assert all((c.start, c.end) == (0, 56) for c in trimmed.train_clips[0] if c.video != 2)  # was (0, 64)
    assert [(c.start, c.end) for c in trimmed.train_clips[0] if c.video == 2] == [(0, 60)]  # the demo's stays
    snapped = _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", demo_index=2,
                          localizer_boundary_snap=8)
    snapped.setup()  # the squares never rest, so every boundary moves somewhere within 8 frames of 64
    ends = {c.end for c in snapped.train_clips[0] if c.video != 2}
    assert ends and all(56 <= e <= 72 for e in ends)
    legacy = _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", localizer_decoding=True)
    assert legacy.hparams.localizer_decoding == "model"  # the earlier boolean switch still reads
    with pytest.raises(LfoInputError, match="localizer_keep_fraction"):
        _datamodule(videos, clip_source="localizer", localizer_ckpt="unused.ckpt", localizer_keep_fraction=0.0)


def test_end_of_training_writes_the_cumulative_reward_figure_and_logs_it_to_wandb(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from lightning.pytorch.loggers import WandbLogger

    rng = np.random.default_rng(10)
    videos = [moving_square_video(rng) for _ in range(6)]
    logger = WandbLogger(project="lfo-test", save_dir=str(tmp_path), offline=True)
    trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=logger, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
                        limit_val_batches=1)
    try:
        trainer.fit(RewardPairwiseModule(n_subtasks=2), datamodule=_datamodule(videos))
    finally:
        logger.experiment.finish()
    png = tmp_path / "plots" / "reward_cumulative.png"
    assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    (run_dir,) = (tmp_path / "wandb").glob("offline-run-*")
    assert list((run_dir / "files" / "media" / "images" / "reward").rglob("cumulative*.png"))


@pytest.mark.parametrize("embedder", ["paper", "keypoints"])
def test_inference_embedder_matches_the_network_with_batchnorm_statistics(embedder):
    """LearnedReward's embedder (BatchNorm and the keypoint sharpness folded, functional) gives g's
    own embeddings in eval mode, for an ensemble too."""
    torch.manual_seed(0)
    net = TimeOrderNet(embedder=embedder)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):  # non-trivial running statistics and affine
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    if embedder == "keypoints":
        net.embedder.log_sharpness.data.fill_(0.7)
    net.eval()
    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8)
    reward = LearnedReward(net)
    with torch.no_grad():
        expected = net.embed(frames.movedim(-1, -3).float() / 255.0)
    assert torch.allclose(reward.embed_frames(frames), expected, atol=1e-5)
    assert not torch.allclose(reward.embed_frames(frames), reward.embed_frames(frames.flip(1)))
    ensemble = TimeOrderEnsemble([net, TimeOrderNet(embedder=embedder).eval()])
    with torch.no_grad():
        expected = ensemble.embed(frames.movedim(-1, -3).float() / 255.0)
    assert torch.allclose(LearnedReward(ensemble).embed_frames(frames), expected, atol=1e-5)
    with pytest.raises(ValueError, match="model.embedder"):
        TimeOrderNet(embedder="resnet")


def test_keypoint_positions_follow_a_blob_by_less_than_a_pixel():
    """The spatial softmax's expected position moves with the map it reads, and a sub-pixel move of
    a soft blob moves it the same way: what the paper's 2x2 grid cannot resolve. The convs are
    replaced by 4x4 pooling, so each colour channel's map is the blurred image itself."""
    embedder = KeypointEmbedder(keypoints=3).eval()
    embedder.convs = torch.nn.AvgPool2d(4)
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")

    def blob(cx: float, cy: float = 32.0) -> torch.Tensor:
        image = torch.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 3.0**2))
        return image.expand(3, 64, 64)[None]

    with torch.no_grad():
        embedder.log_sharpness.fill_(2.0)  # most of each map's mass on the blob
        left, right, far = (embedder.positions(blob(cx))[0] for cx in (30.0, 30.5, 44.0))
        below = embedder.positions(blob(30.0, 40.0))[0]
        assert embedder(blob(30.0)).shape == (1, 32)
    moved = right - left
    assert (moved[:, 0] > 0).all() and (moved[:, 0] > 5 * moved[:, 1].abs()).all()
    assert ((far[:, 0] - left[:, 0]) > 10 * moved[:, 0]).all()
    assert (below[:, 1] > left[:, 1] + 0.1).all() and torch.allclose(below[:, 0], left[:, 0], atol=1e-4)
    # too sharp a softmax is an argmax again: the half-pixel move no longer shows
    embedder.log_sharpness.data.fill_(5.0)
    with torch.no_grad():
        assert (embedder.positions(blob(30.5))[0] - embedder.positions(blob(30.0))[0]).abs().max() < 0.1 * moved[:, 0].min()


def test_pair_augmentation_applies_one_symmetry_to_both_frames_and_keeps_the_order():
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, size=(40, 8, 8, 3), dtype=np.uint8)]
    clips = [[C.Clip(video=0, start=0, end=40, subtask=0)]]
    plain = C.FramePairDataset(frames, clips, length=64, seed=0)
    augmented = C.FramePairDataset(frames, clips, length=64, seed=0, augment=True)
    changed = 0
    for i in range(64):
        a, b = plain[i], augmented[i]
        assert torch.equal(a["label"], b["label"])  # the same pair, the same time order
        pair = a["frames"][0].numpy()
        candidates = [np.rot90(pair, k % 4, axes=(1, 2)) for k in range(8)]
        candidates = [c[:, :, ::-1] if k >= 4 else c for k, c in enumerate(candidates)]
        matches = [k for k, c in enumerate(candidates) if np.array_equal(c, b["frames"][0].numpy())]
        assert matches, i  # both frames went through one and the same symmetry
        changed += matches[0] != 0
    assert changed > 32  # most pairs are transformed


def test_validation_pair_metrics_weigh_each_batch_by_its_pairs(tmp_path):
    # a short last batch counts by its pairs, not as much as a full one
    module = RewardPairwiseModule(n_subtasks=1)
    per_batch = {3: (1.0, 1.0), 1: (3.0, 0.0)}  # pairs -> (loss, accuracy)
    module._pair_losses = lambda batch: tuple(torch.tensor([v]) for v in per_batch[len(batch["label"])])
    batches = [{"label": torch.zeros(3, 1)}, {"label": torch.zeros(1, 1)}]
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.validate(module, dataloaders=torch.utils.data.DataLoader(batches, batch_size=None))
    assert float(trainer.callback_metrics["val/loss"]) == pytest.approx(1.5)  # (3 * 1 + 1 * 3) / 4
    assert float(trainer.callback_metrics["val/pair_acc"]) == pytest.approx(0.75)
