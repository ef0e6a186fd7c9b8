"""RL on learned rewards: the wrappers, PPO, the PPOEvaluation callback, chained execution."""

from __future__ import annotations

import csv
import functools
import json
import multiprocessing
import os
import random
import subprocess
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import lightning as L
import numpy as np
import pytest
import torch
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from cli import ROOT
from lfo.callbacks.ppo_evaluation import PPOEvaluation
from lfo.data.reward_datamodule import RewardClipDataModule
from lfo.envs.colors import color_rgb
from lfo.errors import LfoInputError
from lfo.envs.experts import ReachingExpert
from lfo.envs.reacher import MultiReacherEnv
from lfo.models.components.reward_net import LearnedReward, TimeOrderNet
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.chain import SubtaskPolicy, run_chained
from lfo.rl.ppo import (PPORun, PPOSettings, demo_subtask_pairs, load_policy, observations_from_states, read_curve,
                        save_policy, subtask_env_factory, subtask_target, train_ppo)
from lfo.rl.wrappers import EmbeddingWorker, LearnedRewardVecEnv, LearnedRewardWrapper, RenderFrame

COLORS = (10, 11)
TASK = {"task_colors": list(COLORS), "subtask_colors": [11, 10], "n_joints": 2}




@dataclass
class RecordedVideo:
    """What lfo.data.reacher_videos.Video holds, recorded from the scripted expert."""

    frames: np.ndarray
    labels: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    goal_sequence: tuple
    colors: tuple = COLORS
    task_id: int = 0


def record_expert(order: tuple[int, int], seed: int) -> RecordedVideo:
    """The expert reaching the task's targets in ``order`` (target indices); labels = goal colour ids."""
    env = MultiReacherEnv(n_targets=2, colors=[color_rgb(c) for c in COLORS], goal_sequence=order)
    expert = ReachingExpert()
    obs, info = env.reset(seed=seed, options={"min_start_distance": 0.1})
    frames, labels, states, actions = [env.render()], [COLORS[info["target"]]], [env.get_state()], []
    for _ in range(400):
        action = expert(obs)
        obs, _, terminated, _, info = env.step(action)
        actions.append(action)
        if terminated:
            break
        frames.append(env.render())
        labels.append(COLORS[info["target"]])
        states.append(env.get_state())
    env.close()
    assert terminated, "the expert should finish a two-target task in 400 steps"
    return RecordedVideo(np.stack(frames), np.array(labels), np.stack(states), np.stack(actions),
                         tuple(COLORS[i] for i in order))


@pytest.fixture(scope="module")
def expert_videos() -> list[RecordedVideo]:
    return [record_expert((0, 1) if i % 2 else (1, 0), seed=i) for i in range(10)]


def _random_reward() -> LearnedReward:
    torch.manual_seed(0)
    return LearnedReward(TimeOrderNet())


def _subtask_env(render_mode="rgb_array", max_steps=30):
    env = MultiReacherEnv(n_targets=2, colors=[color_rgb(c) for c in COLORS], goal_sequence=(0,),
                          render_mode=render_mode)
    return TimeLimit(env, max_steps)


# ---- wrappers ---------------------------------------------------------------------------------------
def test_learned_reward_wrapper_passes_check_env():
    env = LearnedRewardWrapper(_subtask_env(), _random_reward())
    # the render check closes the env and SB3 then resets it again, which MultiReacherEnv refuses;
    # rendering is exercised on every step of the wrapper anyway
    check_env(env, skip_render_check=True)
    env.close()


def test_wrapper_refuses_an_env_without_frames():
    with pytest.raises(ValueError, match="rgb_array"):
        LearnedRewardWrapper(_subtask_env(render_mode=None), _random_reward())


def test_vector_reward_is_batched_and_matches_the_single_env_wrapper():
    reward = _random_reward()
    n_envs, steps = 2, 30  # the 30-step limit ends both episodes on the last step
    venv = LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env()) for _ in range(n_envs)]), reward)
    venv.seed(7)
    singles = [LearnedRewardWrapper(_subtask_env(), reward) for _ in range(n_envs)]
    for i, env in enumerate(singles):
        env.reset(seed=7 + i)
    venv.reset()
    rng = np.random.default_rng(0)
    for step in range(steps):
        actions = rng.uniform(-1, 1, size=(n_envs, 2)).astype(np.float32)
        _, rewards, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, reward_i, terminated, truncated, info_i = env.step(actions[i])
            assert rewards[i] == pytest.approx(reward_i, abs=1e-5)
            assert infos[i]["true_reward"] == pytest.approx(info_i["true_reward"])
            assert dones[i] == (terminated or truncated) == (step == steps - 1)
            if dones[i]:
                assert infos[i]["episode_true_return"] == pytest.approx(info_i["episode_true_return"])
    # after the auto-reset every env's anchor is the new episode's first frame
    first_frames = np.stack(venv.env_method("render"))
    assert torch.allclose(venv.tracker.anchors, reward.embed_frames(first_frames), atol=1e-5)
    venv.close()


def _potential_reward() -> LearnedReward:
    torch.manual_seed(0)
    goal = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    return LearnedReward(TimeOrderNet(order_head="difference"), form="potential", goal_frame=goal)


@pytest.mark.parametrize("make_reward,speed_cost,embed_ahead",
                         [(_random_reward, 0.0, None), (_potential_reward, 0.0, None), (_random_reward, 0.01, None),
                          (_random_reward, 0.0, "thread"), (_potential_reward, 0.01, "process"),
                          (_random_reward, 0.0, "process_renders")],
                         ids=["progress", "potential", "progress-with-joint-speed-cost", "progress-embedded-ahead",
                              "potential-embedded-ahead-in-a-process", "progress-rendered-and-embedded-in-a-process"])
def test_deferred_rollout_rewards_equal_the_per_step_ones(make_reward, speed_cost, embed_ahead):
    reward = make_reward()
    n_envs = 2
    # embedded ahead: in a worker thread or process, chunks of 4 frames, while the steps go on;
    # process_renders: the process gets the steps' scenes and renders them itself
    renders = embed_ahead == "process_renders"
    stacks = {defer: LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env(max_steps=7 + i), scenes=renders and defer)
                                                      for i in range(n_envs)]), reward, defer=defer,
                                         joint_speed_cost=speed_cost, embed_ahead=bool(embed_ahead) and defer,
                                         embed_chunk=4, embed_worker="process" if renders else embed_ahead or "thread",
                                         worker_renders=renders and defer)
              for defer in (False, True)}
    for venv in stacks.values():
        venv.seed(3)
        venv.reset()
    rng = np.random.default_rng(1)
    per_step, deferred_zeros, dones = [], [], []
    for step in range(25):  # episodes of 7 and 8 steps: several resets inside the "rollout"
        if step == 12:  # a rollout boundary in the middle of episodes
            # 2 first frames, 12 steps of 2 envs, 2 resets: 28 frames, 7 chunks embedded ahead
            assert len(stacks[True].recorded.embedded) == (7 if embed_ahead else 0)
            first, first_dones = stacks[True].rollout_rewards()
        actions = rng.uniform(-1, 1, size=(n_envs, 2)).astype(np.float32)
        _, r_step, d_step, _ = stacks[False].step(actions)
        _, r_defer, d_defer, _ = stacks[True].step(actions)
        assert np.array_equal(d_step, d_defer)
        per_step.append(r_step), deferred_zeros.append(r_defer), dones.append(d_step)
    second, second_dones = stacks[True].rollout_rewards()
    assert first.shape == (12, n_envs) and second.shape == (13, n_envs)
    assert np.allclose(np.concatenate([first, second]), np.stack(per_step), atol=1e-5)
    assert np.array_equal(np.concatenate([first_dones, second_dones]), np.stack(dones))
    assert np.stack(dones).sum() >= 4 and not np.any(np.stack(deferred_zeros))
    assert len(stacks[True].recorded.frames) <= 2 * n_envs  # only o_0 and the latest frame are kept
    for venv in stacks.values():
        venv.close()


def test_joint_speed_cost_charges_the_squared_joint_speeds_after_each_step():
    reward = _random_reward()
    stacks = {cost: LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env(max_steps=5))]), reward,
                                        joint_speed_cost=cost) for cost in (0.0, 0.5)}
    for venv in stacks.values():
        venv.seed(2)
        venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(12):  # across two auto-resets: the cost is the finished episode's last state's
        actions = rng.uniform(-1, 1, size=(1, 2)).astype(np.float32)
        _, free, _, _ = stacks[0.0].step(actions)
        _, charged, done, info = stacks[0.5].step(actions)
        speeds = stacks[0.5].venv.envs[0].unwrapped.get_state()[2:4]
        if done[0]:
            speeds = info[0]["terminal_observation"][[6, 8]]
        assert np.sum(speeds ** 2) > 0
        assert charged[0] == pytest.approx(free[0] - 0.5 * np.sum(speeds ** 2), rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match="joint_speed_cost"):
        LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env())]), reward, joint_speed_cost=-1.0)
    with pytest.raises(ValueError, match="ppo.joint_speed_cost"):
        PPOSettings(joint_speed_cost=-0.1)  # before any training
    for venv in stacks.values():
        venv.close()


def test_rollout_batched_reward_trains_ppo_exactly_as_the_per_step_one(tmp_path):
    # same seed, same rewards (normalised), same truncation bootstraps: the same policy
    # and so does the rollout's reward rendered and embedded in a worker process, chunks of 32
    variants = {"step": {"reward_batching": "step"}, "rollout": {},
                "rendered_in_a_process": {"embed_ahead": True, "embed_worker": "process", "worker_renders": True,
                                          "embed_chunk": 32}}
    runs = {}
    for name, variant in variants.items():
        settings = PPOSettings(total_timesteps=192, n_steps=48, n_minibatches=4, n_epochs=2, n_envs=2,
                               eval_episodes=0, max_episode_steps=20, normalize_reward=True,
                               progress_bar=False, **variant)
        runs[name] = train_ppo(settings, subtask_env_factory(TASK, 0, 20), _random_reward(), output_dir=tmp_path / name)
    logs = {k: (tmp_path / k / "progress.csv").read_text().splitlines() for k in runs}
    column = logs["step"][0].split(",").index("rollout/ep_rew_mean")
    learned_returns = {k: [float(row.split(",")[column]) for row in rows[1:]] for k, rows in logs.items()}
    assert any(abs(v) > 0 for v in learned_returns["rollout"])
    for name in ("rollout", "rendered_in_a_process"):
        for a, b in zip(runs["step"].model.policy.parameters(), runs[name].model.policy.parameters()):
            assert torch.allclose(a, b, atol=1e-4)
        assert np.allclose(learned_returns["step"], learned_returns[name], atol=1e-4)


def test_reward_batching_setting_is_checked():
    with pytest.raises(ValueError, match="reward_batching"):
        PPOSettings(reward_batching="episode")
    with pytest.raises(ValueError, match="ppo.reward_threads"):
        PPOSettings(reward_threads=-1)
    with pytest.raises(ValueError, match="ppo.embed_ahead"):
        PPOSettings(embed_ahead=True, reward_batching="step")
    with pytest.raises(ValueError, match="ppo.embed_worker"):
        PPOSettings(embed_ahead=True, embed_worker="fork")
    with pytest.raises(ValueError, match="ppo.embed_chunk"):
        PPOSettings(embed_ahead=True, embed_chunk=0)
    with pytest.raises(ValueError, match="ppo.worker_renders .* embed_worker='thread'"):
        PPOSettings(embed_ahead=True, worker_renders=True)


def test_a_worker_that_renders_must_be_a_process_and_needs_scenes():
    with pytest.raises(ValueError, match="must be a process"):
        EmbeddingWorker(_random_reward(), "thread", make_renderer=_subtask_env)
    with pytest.raises(ValueError, match="no scene"):
        RenderFrame(TimeLimit(gym.make("CartPole-v1"), 10), scenes=True)
    # refused before any worker process is started
    children = set(multiprocessing.active_children())
    for scenes, renders in ((False, True), (True, False)):
        with pytest.raises(ValueError, match=rf"worker_renders={renders}\) needs .* RenderFrame\(scenes={renders}\)"):
            LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env(), scenes=scenes)]), _random_reward(),
                                defer=True, embed_ahead=True, embed_worker="process", worker_renders=renders)
    with pytest.raises(ValueError, match="wrap each sub-env in lfo.rl.wrappers.RenderFrame"):
        LearnedRewardVecEnv(DummyVecEnv([_subtask_env]), _random_reward())
    # in a sub-process too, where asking a sub-env for an attribute it lacks would end that process
    venv = SubprocVecEnv([subtask_env_factory(TASK, 0, 20)])
    try:
        with pytest.raises(ValueError, match="wrap each sub-env in lfo.rl.wrappers.RenderFrame"):
            LearnedRewardVecEnv(venv, _random_reward())
        assert venv.get_attr("render_mode") == ["rgb_array"]  # the sub-process is still there
    finally:
        venv.close()
    with pytest.raises(ValueError, match="embed_chunk: expected >= 1"):
        LearnedRewardVecEnv(DummyVecEnv([lambda: RenderFrame(_subtask_env())]), _random_reward(), defer=True,
                            embed_ahead=True, embed_chunk=0)
    # no new process (an earlier test's worker may end meanwhile: it is closed without waiting)
    assert set(multiprocessing.active_children()) <= children


def test_a_worker_process_that_fails_to_start_is_a_clear_error():
    # the process builds its renderer at start-up: one of a 2-pixel image cannot be built there
    worker = EmbeddingWorker(_random_reward(), "process", make_renderer=functools.partial(MultiReacherEnv, image_size=2))
    scenes = np.zeros((4, 12))
    try:
        with pytest.raises(RuntimeError, match="embedding worker process did not start"):
            for _ in range(2):  # a submit before the start-up failed gets a future that fails with the pool
                assert worker.submit(scenes).exception(timeout=120) is not None
    finally:
        worker.close()


HEAVY_PACKAGES = {"stable_baselines3", "lightning", "gymnasium", "pybullet"}
LOADED_HEAVY = f"sorted({{m.split('.')[0] for m in __import__('sys').modules}} & {HEAVY_PACKAGES})"


def test_a_worker_process_loads_neither_sb3_nor_lightning():
    # a spawned process imports the module of each function it runs: its start-up stays short only
    # while lfo.rl.embedding_process stays light (eval is a builtin: asking costs no import)
    reward = _random_reward()
    worker = EmbeddingWorker(reward, "process")
    try:
        assert worker.executor.submit(eval, LOADED_HEAVY).result(timeout=120) == []
        frames = np.zeros((2, 64, 64, 3), np.uint8)
        np.testing.assert_allclose(worker.submit(frames).result(timeout=120), reward.embed_frames(frames).numpy(), atol=1e-6)
    finally:
        worker.close()


def test_importing_train_py_and_lfo_rl_loads_neither_sb3_nor_lightning():
    # a spawned process also re-imports the run's main module, train.py
    script = f"import sys; sys.path.insert(0, {str(ROOT)!r}); import train, lfo.rl; print({LOADED_HEAVY})"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "[]"


def test_reward_threads_apply_to_g_on_the_rollout_only(tmp_path, monkeypatch):
    seen = []
    rollout_rewards = LearnedRewardVecEnv.rollout_rewards

    def recording(self):
        seen.append(torch.get_num_threads())
        return rollout_rewards(self)

    monkeypatch.setattr(LearnedRewardVecEnv, "rollout_rewards", recording)
    before = torch.get_num_threads()
    settings = PPOSettings(total_timesteps=96, n_steps=48, n_minibatches=4, n_epochs=1, eval_episodes=0,
                           max_episode_steps=20, torch_threads=1, reward_threads=2, progress_bar=False)
    train_ppo(settings, subtask_env_factory(TASK, 0, 20), _random_reward(), output_dir=tmp_path)
    assert seen == [2, 2]  # one call per rollout, on reward_threads
    assert torch.get_num_threads() == before


def test_train_ppo_leaves_the_callers_random_generators_as_they_were(tmp_path):
    """SB3 reseeds every global generator: a training that runs PPO in between goes on as if it had not."""
    settings = PPOSettings(total_timesteps=48, n_steps=48, n_minibatches=4, n_epochs=1, eval_episodes=0,
                           max_episode_steps=20, progress_bar=False, seed=3)
    reward = _random_reward()
    torch.manual_seed(11), np.random.seed(11), random.seed(11)
    untouched = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(11), np.random.seed(11), random.seed(11)
    train_ppo(settings, subtask_env_factory(TASK, 0, 20), reward, output_dir=tmp_path)
    assert torch.equal(torch.rand(3), untouched[0]) and np.array_equal(np.random.rand(3), untouched[1])
    assert random.random() == untouched[2]


# ---- PPO pieces ---------------------------------------------------------------------------------------
def test_observations_from_states_match_the_env():
    env = MultiReacherEnv(n_targets=2, goal_sequence=(1,))
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    assert np.allclose(observations_from_states(env.get_state()[None], target=1)[0], obs, atol=1e-5)
    env.close()


def test_subtask_not_in_task_and_bad_settings_are_clear_errors():
    assert subtask_target(TASK, 0) == 1 and subtask_target(TASK, 1) == 0
    with pytest.raises(ValueError, match="subtask 2 is not in the task"):
        subtask_env_factory(TASK, 2)
    with pytest.raises(ValueError, match="unknown PPO setting"):
        PPOSettings.from_dict({"n_step": 10})
    with pytest.raises(ValueError, match="not divisible"):
        _ = PPOSettings(n_steps=100, n_minibatches=32).batch_size
    with pytest.raises(ValueError, match="subtask 5"):
        PPOEvaluation(subtasks=[5]).on_fit_start(None, type("M", (), {"task_info": TASK})())
    # per-subtask settings are checked as ppo is, naming the key
    with pytest.raises(ValueError, match=r"subtask_ppo\.0: unknown PPO setting"):
        PPOEvaluation(subtask_ppo={0: {"n_env": 4}})
    with pytest.raises(ValueError, match=r"subtask_ppo\.1: .*not divisible"):
        PPOEvaluation(ppo={"n_minibatches": 32}, subtask_ppo={1: {"n_steps": 100}})
    with pytest.raises(ValueError, match=r"subtask_ppo\.first: expected a subtask id"):
        PPOEvaluation(subtask_ppo={"first": {"n_envs": 4}})
    with pytest.raises(ValueError, match=r"subtask_ppo\.0: expected a mapping"):
        PPOEvaluation(subtask_ppo={0: 4})
    with pytest.raises(ValueError, match=r"subtask_ppo\.0\.max_episode_steps: .*set it in"):
        PPOEvaluation(subtask_ppo={0: {"max_episode_steps": 50}})
    with pytest.raises(ValueError, match=r"subtask_ppo: subtask 3"):
        PPOEvaluation(subtask_ppo={3: {"n_envs": 2}}).on_fit_start(None, type("M", (), {"task_info": TASK})())
    # settings whose failure would come only after the PPO training, or as a traceback
    with pytest.raises(LfoInputError, match=r"ppo_evaluation.ppo.eval_episodes: expected >= 1"):
        PPOEvaluation(ppo={"eval_episodes": 0})
    with pytest.raises(LfoInputError, match=r"ppo_evaluation.subtask_ppo.1.eval_episodes: expected >= 1"):
        PPOEvaluation(subtask_ppo={1: {"eval_episodes": 0}})
    with pytest.raises(LfoInputError, match=r"ppo_evaluation.subtasks: expected null .* got \[\]"):
        PPOEvaluation(subtasks=[])
    with pytest.raises(LfoInputError, match=r"ppo_evaluation.subtasks: expected null .* got \[0, 0\]"):
        PPOEvaluation(subtasks=[0, 0])
    with pytest.raises(LfoInputError, match=r"ppo_evaluation: unknown PPO setting"):
        PPOEvaluation(ppo={"n_step": 10})
    with pytest.raises(LfoInputError, match=r"PPO runs in one process, and this run has 2"):
        PPOEvaluation().on_fit_start(type("T", (), {"world_size": 2})(), type("M", (), {"task_info": TASK})())


def test_previous_target_start_holds_for_auto_resets_and_leaves_subtask_0_random():
    later = DummyVecEnv([subtask_env_factory(TASK, 1, max_episode_steps=3, render=False, start="previous_target")])
    later.seed(0)
    later.reset()
    env = later.envs[0].unwrapped
    for step in range(7):  # two auto-resets inside
        near = np.linalg.norm(env.fingertip - env.target_positions[subtask_target(TASK, 0)])
        assert near <= env.completion_radius + 0.01, step  # one step moves the fingertip little
        later.step(np.zeros((1, 2)))
    later.close()
    first = [subtask_env_factory(TASK, 0, render=False, start=start)() for start in ("random", "previous_target")]
    observations = [env.reset(seed=4)[0] for env in first]
    assert np.array_equal(*observations)
    with pytest.raises(ValueError, match="subtask_start"):
        subtask_env_factory(TASK, 1, start="home")
    with pytest.raises(ValueError, match="subtask_start"):
        PPOSettings(subtask_start="home")


def test_tiny_ppo_learned_and_true_reward_leave_no_sb3_temp_folders(tmp_path):
    before = {p for p in os.listdir(tempfile.gettempdir()) if p.startswith("SB3-")}
    settings = PPOSettings(total_timesteps=128, n_steps=64, n_minibatches=4, n_epochs=1, n_envs=2,
                           eval_episodes=3, max_episode_steps=20, curve_every=64, curve_episodes=2)
    make_env = subtask_env_factory(TASK, 0, settings.max_episode_steps)
    learned = train_ppo(settings, make_env, _random_reward(), output_dir=tmp_path / "learned")
    true = train_ppo(settings, make_env, None, output_dir=None)
    for run in (learned, true):
        assert run.model.num_timesteps == 128
        assert run.evaluation["episodes"] == 3 and 0.0 <= run.evaluation["success_rate"] <= 1.0
    assert (tmp_path / "learned" / "curve.csv").read_text().startswith("steps,")
    progress = (tmp_path / "learned" / "progress.csv").read_text()
    assert "rollout/ep_rew_mean" in progress and "rollout/ep_true_rew_mean" in progress
    assert "eval_success_rate" in learned.curve[-1]
    model, obs_rms = load_policy(tmp_path / "learned")
    assert np.allclose(obs_rms.mean, learned.obs_rms.mean)
    obs = np.zeros((1, 9), np.float32)
    assert np.allclose(model.predict(obs, deterministic=True)[0], learned.model.predict(obs, deterministic=True)[0])
    after = {p for p in os.listdir(tempfile.gettempdir()) if p.startswith("SB3-")}
    assert after == before


def test_a_failed_policy_save_leaves_the_previous_files_whole(tmp_path):
    class FailingModel:
        def save(self, path):
            Path(path).write_bytes(b"half a zip")
            raise OSError("disk full")

    (tmp_path / "policy.zip").write_bytes(b"the previous policy")
    with pytest.raises(OSError, match="disk full"):
        save_policy(PPORun(FailingModel(), None, [], 0.0, 0.0), tmp_path)
    assert (tmp_path / "policy.zip").read_bytes() == b"the previous policy"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.zip"]


def test_restarts_keep_the_policy_with_the_highest_training_return(tmp_path):
    settings = PPOSettings(total_timesteps=128, n_steps=64, n_minibatches=4, n_epochs=1, n_envs=2,
                           eval_episodes=2, max_episode_steps=20, restarts=3, seed=5, progress_bar=False)
    run = train_ppo(settings, subtask_env_factory(TASK, 0, settings.max_episode_steps), _random_reward(),
                    output_dir=tmp_path)
    record = json.loads((tmp_path / "restarts.json").read_text())
    assert [r["seed"] for r in record] == [5, 6, 7] and record == run.restarts
    returns = [r["training_return"] for r in record]
    assert len(set(returns)) == 3  # the seeds differ, so the choice is a real one
    assert [r["kept"] for r in record] == [r == max(returns) for r in returns]
    assert run.training_return == max(returns) and run.evaluation["episodes"] == 2
    # every restart keeps its log; the kept policy is the one saved at the top
    assert all((tmp_path / f"restart_{i}" / "progress.csv").is_file() for i in range(3))
    model, _ = load_policy(tmp_path)
    obs = np.zeros((1, 9), np.float32)
    assert np.allclose(model.predict(obs, deterministic=True)[0], run.model.predict(obs, deterministic=True)[0])
    with pytest.raises(ValueError, match="restarts"):
        PPOSettings(restarts=0)


def test_restarts_chosen_early_train_only_the_kept_one_on_as_if_never_paused(tmp_path):
    settings = PPOSettings(total_timesteps=128, n_steps=32, n_minibatches=2, n_epochs=1, n_envs=1,
                           eval_episodes=0, max_episode_steps=20, restarts=2, restart_select_at=64, seed=6,
                           progress_bar=False)
    assert settings.steps_per_policy == 128 + 64
    make_env = subtask_env_factory(TASK, 0, settings.max_episode_steps)
    run = train_ppo(settings, make_env, _random_reward(), output_dir=tmp_path)
    record = json.loads((tmp_path / "restarts.json").read_text())
    kept = next(r for r in record if r["kept"])
    # seed 6 keeps its first restart: it waited while the second trained, so the pause is tested
    assert kept["seed"] == 6 and [r["steps"] for r in record] == [128, 64]
    assert sum(r["steps"] for r in record) == settings.steps_per_policy
    assert kept["training_return"] == max(r["training_return"] for r in record)  # the returns at 64 steps
    # the kept restart went on exactly as an uninterrupted run of its seed
    alone = train_ppo(replace(settings, restarts=1, restart_select_at=0, seed=kept["seed"]), make_env,
                      _random_reward(), output_dir=None)
    for ours, theirs in zip(run.model.policy.parameters(), alone.model.policy.parameters()):
        torch.testing.assert_close(ours, theirs)
    assert [row["steps"] for row in run.curve] == [row["steps"] for row in alone.curve]
    with pytest.raises(ValueError, match="restart_select_at"):
        PPOSettings(total_timesteps=100, restart_select_at=200)


def test_steps_per_policy_counts_whole_rollouts_as_ppo_trains_them(tmp_path):
    settings = PPOSettings(total_timesteps=100, n_steps=32, n_minibatches=2, n_epochs=1, n_envs=1,
                           eval_episodes=0, max_episode_steps=20, restarts=2, restart_select_at=40, seed=0,
                           progress_bar=False)
    assert settings.steps_per_policy == 128 + 64  # 100 and 40 rounded up to rollouts of 32
    assert replace(settings, n_envs=2).steps_per_policy == 128 + 64  # rollouts of 64
    assert replace(settings, restarts=1, restart_select_at=0).steps_per_policy == 128
    train_ppo(settings, subtask_env_factory(TASK, 0, settings.max_episode_steps), _random_reward(), output_dir=tmp_path)
    record = json.loads((tmp_path / "restarts.json").read_text())
    assert sum(r["steps"] for r in record) == settings.steps_per_policy


def test_entropy_bonus_falls_on_its_schedule_and_reaches_the_updates(tmp_path):
    settings = PPOSettings(total_timesteps=128, n_steps=32, n_minibatches=2, n_epochs=1, n_envs=1, eval_episodes=0,
                           max_episode_steps=20, ent_coef=0.04, ent_coef_final=0.0, ent_coef_decay_steps=64, seed=0,
                           progress_bar=False)
    assert [settings.ent_coef_at(s) for s in (0, 32, 64, 100)] == [0.04, 0.02, 0.0, 0.0]
    assert replace(settings, ent_coef_decay_steps=0).ent_coef_at(64) == pytest.approx(0.02)  # over total_timesteps
    assert replace(settings, ent_coef_final=None).ent_coef_at(100) == 0.04
    make_env = subtask_env_factory(TASK, 0, settings.max_episode_steps)
    run = train_ppo(settings, make_env, _random_reward(), output_dir=tmp_path)
    with open(tmp_path / "progress.csv", newline="") as f:
        logged = [float(row["train/ent_coef"]) for row in csv.DictReader(f)]
    assert logged == pytest.approx([0.02, 0.0, 0.0, 0.0]) and run.model.ent_coef == 0.0
    # the coefficient reaches PPO's loss: a constant bonus trains other weights from the same seed
    constant = train_ppo(replace(settings, ent_coef_final=None), make_env, _random_reward(), output_dir=None)
    assert not all(torch.equal(a, b) for a, b in zip(run.model.policy.parameters(), constant.model.policy.parameters()))
    with pytest.raises(ValueError, match="ent_coef_decay_steps"):
        PPOSettings(ent_coef_decay_steps=-1)


# ---- chained execution -------------------------------------------------------------------------------
class RecordingExpert:
    """SB3-style predict() around the scripted expert; counts its calls."""

    def __init__(self):
        self.expert, self.calls = ReachingExpert(), 0

    def predict(self, obs, deterministic=True):
        self.calls += 1
        return np.stack([self.expert(o) for o in obs]), None


class StandStill(RecordingExpert):
    def predict(self, obs, deterministic=True):
        self.calls += 1
        return np.zeros((len(obs), 2), np.float32), None


def test_chained_execution_switches_policy_when_a_subtask_completes():
    policies = [SubtaskPolicy(RecordingExpert()), SubtaskPolicy(RecordingExpert())]
    result = run_chained(policies, TASK, n_trials=3, seed=0, max_steps_per_subtask=150, record=True)
    assert result["success_rate"] == 1.0 and result["subtask_reached"] == [1.0, 1.0]
    for used in result["trials"]:
        switch = used.index(1)
        assert switch > 0 and set(used[:switch]) == {0} and set(used[switch:]) == {1}
    assert policies[0].model.calls > 0 and policies[1].model.calls > 0
    # a second policy that never reaches its target: the first subtask still completes, the task fails
    stuck = run_chained([SubtaskPolicy(RecordingExpert()), SubtaskPolicy(StandStill())], TASK, n_trials=2,
                        seed=0, max_steps_per_subtask=150)
    assert stuck["success_rate"] == 0.0 and stuck["subtask_reached"][0] == 1.0
    with pytest.raises(ValueError, match="2 subtasks"):
        run_chained(policies[:1], TASK, n_trials=1, seed=0)


# ---- learned reward on the reacher and the callback ---------------------------------------------------
def _fit_reward(videos, tmp_path, max_steps, callbacks=()) -> tuple[RewardPairwiseModule, L.Trainer]:
    L.seed_everything(0)
    datamodule = RewardClipDataModule(videos=videos, n_subtasks=2, train_pairs_per_epoch=32 * max_steps,
                                      val_pairs=64, batch_size=32, seed=0)
    module = RewardPairwiseModule(n_subtasks=2)
    trainer = L.Trainer(max_steps=max_steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
                        callbacks=list(callbacks), num_sanity_val_steps=0)
    trainer.fit(module, datamodule=datamodule)
    return module, trainer


def test_reward_sign_approaching_and_leaving_the_subtask_target(expert_videos, tmp_path):
    """The sign of R_t along a two-step execution g was trained on (how well g generalises to new
    executions is what val/spearman_own measures, on held-out videos)."""
    module, trainer = _fit_reward(expert_videos, tmp_path, max_steps=150)
    signs = []
    for v in trainer.datamodule.train_videos[:4]:
        video = expert_videos[v]
        first_color = video.goal_sequence[0]
        switch = int(np.flatnonzero(video.labels != first_color)[0])
        rewards = module.reward(TASK["subtask_colors"].index(first_color))(torch.from_numpy(video.frames)[None])[0]
        # towards the first goal: positive; away from it, towards the second goal: negative
        signs.append((rewards[: switch - 1].sum().item() > 0, rewards[switch:].sum().item() < 0))
    assert all(approach and leave for approach, leave in signs), signs


def test_tiny_ppo_runs_through_the_callback(expert_videos, tmp_path, monkeypatch):
    import lfo.callbacks.ppo_evaluation as ppo_evaluation
    import lfo.rl.ppo as ppo_module

    # what the callback hands each PPO run, and the behavioural cloning that run then does
    handed, cloned = [], []
    train_ppo, behavior_clone = ppo_evaluation.train_ppo, ppo_module.behavior_clone

    def recording_train_ppo(settings, make_env, reward, output_dir, bc_pairs):
        handed.append((Path(output_dir).name, reward, bc_pairs))
        return train_ppo(settings, make_env, reward, output_dir, bc_pairs)

    def recording_behavior_clone(model, observations, actions, *args, **kwargs):
        cloned.append(len(actions))
        return behavior_clone(model, observations, actions, *args, **kwargs)

    monkeypatch.setattr(ppo_evaluation, "train_ppo", recording_train_ppo)
    monkeypatch.setattr(ppo_module, "behavior_clone", recording_behavior_clone)
    callback = PPOEvaluation(
        ppo={"total_timesteps": 64, "n_steps": 32, "n_minibatches": 2, "n_epochs": 1, "eval_episodes": 2,
             "max_episode_steps": 16, "bc_epochs": 1},
        gt_reward=True, behavior_cloning=True, chain_trials=2,
        subtask_ppo={0: {"n_envs": 2, "n_steps": 16}},  # subtask 0 on two envs, subtask 1 on ppo's one
    )
    module, trainer = _fit_reward(expert_videos[:6], tmp_path, max_steps=2, callbacks=[callback])
    # the learned reward for "ppo", the true one (None) for "ppo_gt"; each warm-started on its subtask's demo pairs
    assert [name for name, _, _ in handed] == ["ppo_subtask_0", "ppo_subtask_1", "ppo_gt_subtask_0", "ppo_gt_subtask_1"]
    demo_pairs = [demo_subtask_pairs(module.task_info, k) for k in (0, 1)]
    for name, reward, (observations, actions) in handed:
        assert isinstance(reward, LearnedReward) != name.startswith("ppo_gt"), name
        np.testing.assert_array_equal(observations, demo_pairs[int(name[-1])][0])
        np.testing.assert_array_equal(actions, demo_pairs[int(name[-1])][1])
    assert cloned == [len(demo_pairs[k][1]) for k in (0, 1, 0, 1)]
    metrics = trainer.callback_metrics
    for key in ["ppo/success_rate", "ppo/true_return", "ppo/success_rate_subtask_1", "ppo_gt/success_rate",
                "ppo/whole_task_success"]:
        assert key in metrics, key
    assert (tmp_path / "ppo" / "final" / "results.json").is_file()
    assert (tmp_path / "ppo" / "final" / "ppo_subtask_0" / "progress.csv").is_file()
    results = json.loads((tmp_path / "ppo" / "final" / "results.json").read_text())
    assert results["success_curves"] == "success_curves.png"
    assert results["subtasks"]["ppo_subtask_0"]["ppo_overrides"] == {"n_envs": 2, "n_steps": 16}
    assert "ppo_overrides" not in results["subtasks"]["ppo_subtask_1"]
    for prefix in ("ppo", "ppo_gt"):
        assert [load_policy(tmp_path / "ppo" / "final" / f"{prefix}_subtask_{k}")[0].n_envs for k in (0, 1)] == [2, 1]
    assert (tmp_path / "ppo" / "final" / "success_curves.png").stat().st_size > 0
    # the curve each policy wrote reads back as the run recorded it
    curve = read_curve(tmp_path / "ppo" / "final" / "ppo_gt_subtask_1")
    assert [row["steps"] for row in curve] == [32.0, 64.0] and "train_success_rate" in curve[0]


def test_configs_compose_and_run_reward_training_with_ppo_evaluation(expert_videos, tmp_path):
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.utils import instantiate

    from lfo import runs

    GlobalHydra.instance().clear()
    root = Path(__file__).resolve().parents[1]
    with initialize_config_dir(config_dir=str(root / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[
            "model=reward_pairwise", "data=reward_clips", "callbacks=[default,ppo_evaluation]",
            f"paths.output_dir={tmp_path}", "data.batch_size=8", "data.val_pairs=16",
            "callbacks.ppo_evaluation.ppo.total_timesteps=32", "callbacks.ppo_evaluation.ppo.n_steps=32",
            "callbacks.ppo_evaluation.ppo.n_minibatches=2", "callbacks.ppo_evaluation.ppo.n_epochs=1",
            "callbacks.ppo_evaluation.ppo.eval_episodes=1", "callbacks.ppo_evaluation.ppo.max_episode_steps=8",
            "callbacks.ppo_evaluation.subtasks=[1]",
        ])
    datamodule = instantiate(cfg.data, videos=expert_videos[:6])
    module = instantiate(cfg.model)
    callbacks = runs.instantiate_group(cfg.callbacks)
    trainer = L.Trainer(max_steps=2, limit_val_batches=1, val_check_interval=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path,
                        callbacks=[c for c in callbacks if not isinstance(c, L.pytorch.callbacks.ProgressBar)])
    trainer.fit(module, datamodule=datamodule)
    assert "ppo/success_rate_subtask_1" in trainer.callback_metrics
    assert "ppo/success_rate_subtask_0" not in trainer.callback_metrics
    assert list((tmp_path / "checkpoints").glob("*.ckpt"))
    assert (tmp_path / "plots" / "reward_cumulative.png").is_file()
    # the final PPO trained on g's best checkpoint (by val/pair_acc), not on whatever the last step left
    best = Path(json.loads((tmp_path / "ppo" / "final" / "results.json").read_text())["reward_weights"])
    checkpoint = next(c for c in trainer.callbacks if isinstance(c, L.pytorch.callbacks.ModelCheckpoint))
    assert checkpoint.monitor == "val/pair_acc"
    assert best == Path(checkpoint.best_model_path) and best.parent == tmp_path / "checkpoints" and best.is_file()


def test_reward_weights_option_is_checked():
    with pytest.raises(ValueError, match="reward_weights"):
        PPOEvaluation(reward_weights="newest")


def test_behavior_cloning_fits_the_demo_actions(expert_videos):
    from stable_baselines3 import PPO

    from lfo.rl.ppo import behavior_clone, demo_subtask_pairs

    video = expert_videos[1]
    task = {**TASK, "subtask_colors": list(video.goal_sequence), "demo_states": video.states,
            "demo_actions": video.actions, "demo_labels": video.labels}
    observations, actions = demo_subtask_pairs(task, 0)
    assert len(observations) == int((video.labels == video.goal_sequence[0]).sum())
    # the observations name the subtask's own goal: each subtask's demo ends with the fingertip on it
    # (observation columns: goal x, y, then fingertip - goal)
    for k in range(len(video.goal_sequence)):
        last = demo_subtask_pairs(task, k)[0][-1]
        assert np.linalg.norm(last[2:4]) < 0.05, (k, last[:4])
    model = PPO("MlpPolicy", DummyVecEnv([lambda: _subtask_env()]), seed=0, device="cpu")

    def error() -> float:
        predicted, _ = model.predict(observations, deterministic=True)
        return float(np.mean((predicted - np.clip(actions, -1, 1)) ** 2))

    before = error()
    behavior_clone(model, observations, actions, epochs=30, lr=1e-3, batch_size=32, seed=0)
    assert error() < 0.5 * before
    with pytest.raises(ValueError, match="state-action pairs"):
        demo_subtask_pairs(TASK, 0)


def test_read_curve_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="curve.csv"):
        read_curve(tmp_path)
    (tmp_path / "curve.csv").write_text("success\n0.5\n")
    with pytest.raises(ValueError, match="'steps'"):
        read_curve(tmp_path / "curve.csv")
