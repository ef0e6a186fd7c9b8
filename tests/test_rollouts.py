"""Rollout videos of PPO policies (lfo.rl.rollouts, PPOEvaluation.rollout_videos) and SB3's progress bar."""

from __future__ import annotations

import json

import cv2
import lightning as L
import numpy as np
import pytest
from lightning.pytorch.callbacks import RichProgressBar
from lightning.pytorch.demos.boring_classes import BoringModel
from PIL import Image

from lfo.callbacks.ppo_evaluation import PPOEvaluation
from lfo.envs.experts import ReachingExpert
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.chain import SubtaskPolicy, run_chained
from lfo.rl.ppo import PPOSettings, subtask_env_factory, train_ppo
from lfo.rl.rollouts import (count_video_frames, filmstrip, record_chained, record_episodes, write_rollouts,
                             write_video)

TASK = {"task_colors": [10, 11], "subtask_colors": [11, 10], "n_joints": 2}
TINY_PPO = {"total_timesteps": 64, "n_steps": 32, "n_minibatches": 2, "n_epochs": 1, "eval_episodes": 1,
            "max_episode_steps": 12, "progress_bar": False}


@pytest.fixture(scope="module")
def tiny_policy() -> SubtaskPolicy:
    settings = PPOSettings(total_timesteps=256, n_steps=128, n_minibatches=4, n_epochs=2, eval_episodes=1,
                           max_episode_steps=20, progress_bar=False)
    run = train_ppo(settings, subtask_env_factory(TASK, 0, settings.max_episode_steps))
    assert run.obs_rms is not None
    return SubtaskPolicy(run.model, run.obs_rms)


def test_rollouts_of_a_tiny_ppo_are_written_and_read_back(tiny_policy, tmp_path):
    make_env = subtask_env_factory(TASK, 0, max_episode_steps=20)
    rollouts = record_episodes(tiny_policy, make_env, n_episodes=2, seed=7)
    # an untrained policy does not reach the target in 20 steps: the time limit ends each episode
    assert [r.frames.shape for r in rollouts] == [(21, 64, 64, 3)] * 2
    assert not np.array_equal(rollouts[0].frames, rollouts[1].frames)  # two start poses
    assert rollouts[0].video_array().shape == (21, 3, 64, 64)
    # deterministic: the same seed films the same episode
    again = record_episodes(tiny_policy, make_env, n_episodes=1, seed=7)
    np.testing.assert_array_equal(again[0].frames, rollouts[0].frames)
    # the cap on steps holds even where the env would go on
    assert len(record_episodes(tiny_policy, make_env, n_episodes=1, seed=7, max_steps=5)[0].frames) == 6

    write_rollouts(rollouts, tmp_path / "rollouts")
    for i, rollout in enumerate(rollouts):
        paths = rollout.paths
        assert paths["mp4"] == tmp_path / "rollouts" / f"episode_{i}.mp4"
        assert count_video_frames(paths["mp4"]) == 21
        capture = cv2.VideoCapture(str(paths["mp4"]))
        ok, first = capture.read()
        capture.release()
        assert ok and first.shape == (64, 64, 3)
        # lossy codec: close to the first frame, not equal (BGR on disk, RGB in memory)
        assert np.abs(first[..., ::-1].astype(int) - rollout.frames[0]).mean() < 10
        strip = cv2.imread(str(paths["png"]))
        assert strip.shape == (64, 8 * 64 + 7 * 2, 3)
        with Image.open(paths["gif"]) as gif:
            assert gif.n_frames == 21 and gif.size == (64, 64)
    assert not list((tmp_path / "rollouts").glob(".*"))  # no temporary files left


def test_filmstrip_and_video_writer_check_their_input(tmp_path):
    frames = np.zeros((3, 8, 8, 3), np.uint8)
    frames[2] = 255
    strip = filmstrip(frames, n_frames=8, gap=1)
    assert strip.shape == (8, 3 * 8 + 2, 3)  # never more frames than the episode has
    assert strip[:, -8:].min() == 255  # the last frame is shown
    with pytest.raises(ValueError, match="uint8"):
        write_video(frames.astype(np.float32), tmp_path / "bad.mp4")
    assert not list(tmp_path.iterdir())


class ExpertPolicy:
    """SB3-style predict() around the scripted expert (raw observations: no obs_rms)."""

    def __init__(self):
        self.expert = ReachingExpert()

    def predict(self, obs, deterministic=True):
        return np.stack([self.expert(o) for o in obs]), None


def test_chained_rollout_films_the_first_measured_trial():
    policies = [SubtaskPolicy(ExpertPolicy()), SubtaskPolicy(ExpertPolicy())]
    rollout = record_chained(policies, TASK, seed=3, max_steps_per_subtask=150)
    measured = run_chained(policies, TASK, n_trials=1, seed=3, max_steps_per_subtask=150, record=True)
    assert rollout.success and measured["success_rate"] == 1.0
    assert rollout.steps == len(measured["trials"][0])  # the same trial, frame for frame
    assert rollout.frames.shape[1:] == (64, 64, 3)


def test_callback_writes_rollouts_and_logs_videos_to_offline_wandb(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from lightning.pytorch.loggers import WandbLogger

    logger = WandbLogger(project="lfo-test", save_dir=str(tmp_path), offline=True)
    trainer = L.Trainer(logger=logger, accelerator="cpu", default_root_dir=tmp_path, enable_progress_bar=False,
                        enable_model_summary=False)
    module = RewardPairwiseModule(n_subtasks=2)  # untrained g: a reward all the same
    module.task_info = dict(TASK)
    callback = PPOEvaluation(ppo=TINY_PPO, chain_trials=1, rollout_videos=2, output_dir=str(tmp_path / "run"))
    try:
        callback.on_train_end(trainer, module)
    finally:
        logger.experiment.finish()
    root = tmp_path / "run" / "ppo" / "final"
    for name, episodes in [("ppo_subtask_0", 2), ("ppo_subtask_1", 2), ("whole_task", 1)]:
        for i in range(episodes):
            video = root / name / "rollouts" / f"episode_{i}.mp4"
            assert count_video_frames(video) >= 2, video
            assert video.with_suffix(".png").is_file() and video.with_suffix(".gif").is_file()
        assert not (root / name / "rollouts" / f"episode_{episodes}.mp4").exists()
    results = json.loads((root / "results.json").read_text())
    assert [r["video"] for r in results["subtasks"]["ppo_subtask_1"]["rollouts"]] == [
        "ppo_subtask_1/rollouts/episode_0.mp4", "ppo_subtask_1/rollouts/episode_1.mp4"]
    assert results["whole_task"]["rollouts"][0]["steps"] >= 1
    (run_dir,) = (tmp_path / "wandb").glob("offline-run-*")
    media = run_dir / "files" / "media"
    videos = sorted(p.relative_to(media).as_posix() for p in media.rglob("*.gif"))
    assert len(videos) == 5
    assert sum(v.startswith("videos/ppo_rollouts/final/ppo_subtask_0/videos") for v in videos) == 2
    assert sum(v.startswith("videos/ppo_rollouts/final/whole_task/videos") for v in videos) == 1
    images = sorted(p.relative_to(media / "images").as_posix() for p in (media / "images").rglob("*.png"))
    assert len(images) == 6  # the 5 filmstrips and the success curves
    assert sum(image.startswith("ppo_curves/final") for image in images) == 1, images


def test_rollout_videos_zero_writes_none(tmp_path):
    trainer = L.Trainer(logger=False, accelerator="cpu", default_root_dir=tmp_path, enable_progress_bar=False,
                        enable_model_summary=False)
    module = RewardPairwiseModule(n_subtasks=2)
    module.task_info = dict(TASK)
    PPOEvaluation(ppo=TINY_PPO, subtasks=[0], rollout_videos=0, output_dir=str(tmp_path)).on_train_end(trainer, module)
    assert (tmp_path / "ppo" / "final" / "results.json").is_file()
    assert not list(tmp_path.rglob("rollouts"))
    with pytest.raises(ValueError, match="rollout_videos"):
        PPOEvaluation(rollout_videos=-1)


class PPOAtTrainEnd(L.Callback):
    """PPO with its progress bar while Lightning's rich bar is still live (as PPOEvaluation runs)."""

    def on_train_end(self, trainer, pl_module):
        settings = PPOSettings(total_timesteps=64, n_steps=32, n_minibatches=2, n_epochs=1, eval_episodes=0,
                               max_episode_steps=12, progress_bar=True)
        self.steps = train_ppo(settings, subtask_env_factory(TASK, 0, 12)).model.num_timesteps


def test_ppo_progress_bar_runs_inside_lightnings_rich_progress_bar(tmp_path):
    # SB3's bar needs tqdm and rich (an ImportError otherwise); two live rich displays at once
    # raised LiveError in older rich
    ppo = PPOAtTrainEnd()
    trainer = L.Trainer(max_steps=2, limit_val_batches=0, logger=False, enable_checkpointing=False,
                        accelerator="cpu", default_root_dir=tmp_path, callbacks=[RichProgressBar(), ppo],
                        enable_model_summary=False)
    trainer.fit(BoringModel())
    assert ppo.steps == 64
