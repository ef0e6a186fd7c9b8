"""PPO (stable-baselines3) for one subtask, on the learned or the ground-truth reward.

The RL problem per subtask (REFERENCE §4): a :class:`~lfo.envs.reacher.MultiReacherEnv` showing the
task's targets with ``goal_sequence=(target of subtask k,)``; the episode ends when that target is
reached (the env's completion rule) or after 150 steps; success = reached within 150 steps.

Defaults are the original's (REFERENCE §4): MLP 2x64 tanh with a separate value net, n_steps 2048,
32 minibatches, 10 epochs, lambda 0.95, gamma 0.99, entropy 0, lr 3e-4, clip 0.2, observation
normalisation; every one is a field of :class:`PPOSettings`. SB3 gets an explicit logger (CSV in
the run folder, or none), so it never leaves ``SB3-*`` folders in the temp directory.

A *task* here is a small dict, the one the reward DataModule builds and the reward checkpoint keeps:
``{"task_colors": [colour ids of the shown targets, in env target order],
"subtask_colors": [colour ids in the demo's order], "n_joints": 2}``.
"""

from __future__ import annotations

import copy
import csv
import json
import pickle
import random
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import (DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor, VecNormalize,
                                              unwrap_vec_wrapper)

from lfo import runs
from lfo.envs.colors import color_rgb
from lfo.envs.reacher import MultiReacherEnv
from lfo.models.components.reward_net import LearnedReward
from lfo.rl.wrappers import EMBED_WORKERS, ROLLOUT_CHUNK, LearnedRewardVecEnv, RenderFrame


VEC_ENVS = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}
SUBTASK_STARTS = ("random", "previous_target")
# the random streams of a run's measurements, offset from its PPO seed so that they never meet
# the training episodes: evaluation episodes, chained whole-task trials, filmed rollouts
EVALUATION_SEED_OFFSET, CHAINED_SEED_OFFSET, ROLLOUT_SEED_OFFSET = 1_000_000, 2_000_000, 3_000_000


@dataclass
class PPOSettings:
    total_timesteps: int = 1_000_000
    n_envs: int = 1
    # "dummy": all envs in this process; "subproc": one process per env (renders in parallel)
    vec_env: str = "dummy"
    n_steps: int = 2048  # per env and rollout
    n_minibatches: int = 32
    n_epochs: int = 10
    gae_lambda: float = 0.95
    gamma: float = 0.99
    ent_coef: float = 0.0
    # beyond the paper: the entropy bonus falls linearly from ent_coef to ent_coef_final over the
    # first ent_coef_decay_steps env steps (0: over total_timesteps), then stays (None: constant).
    # A constant 0.01 keeps the action noise near 1 on [-1, 1] torques; falling to 0 by 2e5 of 3e5
    # steps gave the best single runs, not a better four-seed mean (docs/results.md, Table II,
    # sixteenth session)
    ent_coef_final: float | None = None
    ent_coef_decay_steps: int = 0
    # beyond the paper: each learned-reward step also loses this times the sum of squared joint
    # speeds (rad/s); the undamped arm's joint 0 is otherwise free to spin through the goal
    # (lfo.rl.wrappers; docs/results.md, Table II, sixteenth session). Not applied to the env's reward
    joint_speed_cost: float = 0.0
    learning_rate: float = 3e-4
    clip_range: float = 0.2
    net_arch: Sequence[int] = (64, 64)
    normalize_obs: bool = True
    normalize_reward: bool = False
    # learned reward: "rollout" computes it for a whole rollout at once, before the advantages
    # (LearnedRewardRolloutBuffer; same rewards, far fewer calls of g); "step": once per env step
    reward_batching: str = "rollout"
    max_episode_steps: int = 150
    # where subtask k > 0's episodes start: "random" (the paper) or "previous_target" (subtask_env_factory)
    subtask_start: str = "random"
    eval_episodes: int = 300
    # success-vs-steps curve: a deterministic evaluation of `curve_episodes` every `curve_every`
    # env steps (0: only the training episodes' success, which costs nothing)
    curve_every: int = 0
    curve_episodes: int = 50
    # behavioural-cloning warm start on the demo's state-action pairs of the subtask
    bc_epochs: int = 0
    bc_lr: float = 1e-3
    bc_batch_size: int = 64
    # SB3 recommends the CPU for small MLP policies; "auto" uses a GPU when there is one
    device: str = "cpu"
    # CPU threads for torch while PPO runs (restored after): with tiny nets and batches, more
    # threads mostly wait on each other (1 was ~18x faster than 2 for g on a busy 2-core machine)
    torch_threads: int = 1
    # CPU threads for g on a whole rollout's frames (reward_batching=rollout), the one large batch of
    # the run (0: torch_threads). More than 1 pays only on an otherwise idle machine
    reward_threads: int = 0
    # with reward_batching=rollout: embed the rollout's frames in a worker while it runs, so g can
    # use a second CPU core beside the env and the policy (off: all at the rollout's end)
    embed_ahead: bool = False
    # embed_ahead's worker: thread (shares this process's GIL; no reliable gain on the 2-core CPU) |
    # process (CPU only: a spawned process with its own GIL; alone, no reliable gain either, the
    # frames' pickling being the likely cost, not timed), docs/benchmarks.md
    embed_worker: str = "thread"
    # frames per call of g when embedding ahead: the rollout's end waits for the last chunk, so
    # smaller chunks leave less of g unhidden (256 frames cost no more per frame than 1 024)
    embed_chunk: int = 256
    # with embed_worker=process: the worker renders the frames too, from each step's scene (the arm's
    # joint angles, the targets), so the main process neither renders nor sends images: 1.17-1.66x
    # the learned-reward PPO without a worker on long runs, given a free second core; no reliable gain
    # beside other jobs (docs/benchmarks.md)
    worker_renders: bool = False
    # SB3's rich progress bar over the PPO steps
    progress_bar: bool = True
    seed: int = 0
    # beyond the paper: train this many policies (seeds seed, seed + 1, ...) and keep the one whose
    # last training episodes earned the most of the reward it trains on (no ground truth is used)
    restarts: int = 1
    # with restarts: choose among them at this many steps and train only the kept one on to
    # total_timesteps (0: every restart trains to total_timesteps). The kept run is the same as an
    # uninterrupted run of its seed; only the choice is made earlier
    restart_select_at: int = 0

    @classmethod
    def from_dict(cls, values: dict | None) -> "PPOSettings":
        values = dict(values or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown PPO setting(s) {unknown}; expected some of {sorted(known)}")
        settings = cls(**values)
        _ = settings.batch_size  # divisibility checked now, not after reward training
        return settings

    def __post_init__(self):
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"ppo.vec_env: expected one of {sorted(VEC_ENVS)}, got {self.vec_env!r}")
        if self.subtask_start not in SUBTASK_STARTS:
            raise ValueError(f"ppo.subtask_start: expected one of {SUBTASK_STARTS}, got {self.subtask_start!r}")
        if self.reward_threads < 0:
            raise ValueError(f"ppo.reward_threads: expected 0 (torch_threads) or more, got {self.reward_threads}")
        if self.embed_worker not in EMBED_WORKERS:
            raise ValueError(f"ppo.embed_worker: expected one of {EMBED_WORKERS}, got {self.embed_worker!r}")
        if self.embed_chunk < 1:
            raise ValueError(f"ppo.embed_chunk: expected >= 1 frames, got {self.embed_chunk}")
        if self.embed_ahead and self.reward_batching != "rollout":
            raise ValueError("ppo.embed_ahead embeds a rollout's frames while it runs: it needs ppo.reward_batching=rollout")
        if self.worker_renders and not (self.embed_ahead and self.embed_worker == "process"):
            raise ValueError("ppo.worker_renders renders in the embedding worker process: it needs ppo.embed_ahead=true "
                             f"and ppo.embed_worker=process, got embed_ahead={self.embed_ahead}, "
                             f"embed_worker={self.embed_worker!r}")
        if self.restarts < 1:
            raise ValueError(f"ppo.restarts: expected at least 1, got {self.restarts}")
        if not 0 <= self.restart_select_at <= self.total_timesteps:
            raise ValueError(f"ppo.restart_select_at: expected 0 (off) up to total_timesteps "
                             f"({self.total_timesteps}), got {self.restart_select_at}")
        if self.joint_speed_cost < 0:
            raise ValueError(f"ppo.joint_speed_cost: expected >= 0 (0: off), got {self.joint_speed_cost}")
        if self.ent_coef_decay_steps < 0:
            raise ValueError(f"ppo.ent_coef_decay_steps: expected >= 0 (0: over total_timesteps), got {self.ent_coef_decay_steps}")
        if self.reward_batching not in ("rollout", "step"):
            raise ValueError(f"ppo.reward_batching: expected 'rollout' or 'step', got {self.reward_batching!r}")

    def ent_coef_at(self, steps: int) -> float:
        """The entropy coefficient of the update after ``steps`` env steps."""
        if self.ent_coef_final is None:
            return self.ent_coef
        span = self.ent_coef_decay_steps or self.total_timesteps
        fraction = min(1.0, steps / span) if span > 0 else 1.0
        return self.ent_coef + fraction * (self.ent_coef_final - self.ent_coef)

    @property
    def steps_per_policy(self) -> int:
        """Env steps spent on one policy, all restarts counted (the kept one trains to the end).
        PPO trains in whole rollouts, so each budget is rounded up to one (3e5 with 2 048-step
        rollouts is 301 056)."""
        select_at = self.restart_select_at or self.total_timesteps
        return self._whole_rollouts(self.total_timesteps) + (self.restarts - 1) * self._whole_rollouts(select_at)

    @property
    def rollout_size(self) -> int:
        """Env steps in one rollout (all envs), the unit PPO trains and stops in."""
        return self.n_steps * self.n_envs

    def _whole_rollouts(self, steps: int) -> int:
        return -(-steps // self.rollout_size) * self.rollout_size

    @property
    def batch_size(self) -> int:
        rollout = self.rollout_size
        if rollout % self.n_minibatches:
            raise ValueError(
                f"ppo: n_steps * n_envs = {rollout} is not divisible by n_minibatches = {self.n_minibatches}"
            )
        return rollout // self.n_minibatches


# ---- environments ------------------------------------------------------------------------------
def subtask_target(task: dict, subtask: int) -> int:
    """Target index (in the env) of the task's subtask ``subtask``; clear error if there is none."""
    subtask_colors = list(task["subtask_colors"])
    if not 0 <= int(subtask) < len(subtask_colors):
        raise ValueError(
            f"subtask {subtask} is not in the task: it has subtasks 0..{len(subtask_colors) - 1} "
            f"(colours {subtask_colors} in the demo's order)"
        )
    task_colors = list(task["task_colors"])
    color = subtask_colors[int(subtask)]
    if color not in task_colors:
        raise ValueError(f"subtask {subtask}'s colour {color} is not among the task's targets {task_colors}")
    return task_colors.index(color)


def make_task_env(task: dict, goal_sequence: Sequence[int], render: bool = True, image_size: int = 64) -> MultiReacherEnv:
    return MultiReacherEnv(
        n_targets=len(task["task_colors"]),
        colors=[color_rgb(c) for c in task["task_colors"]],
        goal_sequence=tuple(goal_sequence),
        n_joints=int(task.get("n_joints", 2)),
        render_mode="rgb_array" if render else None,
        image_size=image_size,
    )


class DefaultResetOptions(gym.Wrapper):
    """Every reset gets these ``options`` (vector envs auto-reset without any), the caller's on top."""

    def __init__(self, env: gym.Env, **options):
        super().__init__(env)
        self.default_options = options

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={**self.default_options, **(options or {})})


def subtask_env_factory(task: dict, subtask: int, max_episode_steps: int = 150,
                        render: bool = True, start: str = "random") -> Callable[[], gym.Env]:
    """A no-argument constructor of subtask ``subtask``'s env (validated now, built later).

    ``start``: ``"random"``, the paper's uniform start pose; ``"previous_target"`` (beyond the
    paper), subtask k > 0 starts at rest within the completion radius of subtask k - 1's target,
    where its clips start and where the chained whole task hands over (subtask 0 starts at random)."""
    if start not in SUBTASK_STARTS:
        raise ValueError(f"ppo.subtask_start: expected one of {SUBTASK_STARTS}, got {start!r}")
    target = subtask_target(task, subtask)
    options = {}
    if start == "previous_target" and subtask > 0:
        options["start_near_target"] = subtask_target(task, subtask - 1)

    def make() -> gym.Env:
        env = make_task_env(task, (target,), render=render)
        return TimeLimit(DefaultResetOptions(env, **options) if options else env, max_episode_steps)

    return make


def make_vec_env(make_env: Callable[[], gym.Env], n_envs: int, reward: LearnedReward | None,
                 seed: int, normalize_obs: bool = True, normalize_reward: bool = False,
                 gamma: float = 0.99, vec_env: str = "dummy", defer_reward: bool = False,
                 joint_speed_cost: float = 0.0, embed_ahead: bool = False, embed_worker: str = "thread",
                 embed_threads: int = 1, embed_chunk: int = ROLLOUT_CHUNK, worker_renders: bool = False) -> VecEnv:
    """The training stack (see :mod:`lfo.rl.wrappers` for why the monitor sits where it does).

    ``defer_reward``: the learned reward is computed per rollout by :class:`LearnedRewardRolloutBuffer`,
    which then also normalises it, so VecNormalize here normalises observations only; with
    ``embed_ahead`` its frames are embedded while the rollout runs, ``embed_chunk`` at a time, in a
    worker thread or process (``embed_worker``) with ``embed_threads`` torch threads; with
    ``worker_renders`` that process renders them too, and the sub-envs keep only their scenes."""
    vec_class = VEC_ENVS[vec_env]
    if reward is not None:
        rendering = vec_class([lambda: RenderFrame(make_env(), scenes=worker_renders) for _ in range(n_envs)])
        try:
            venv = LearnedRewardVecEnv(rendering, reward, defer=defer_reward, joint_speed_cost=joint_speed_cost,
                                       embed_ahead=embed_ahead, embed_chunk=embed_chunk, embed_worker=embed_worker,
                                       embed_threads=embed_threads, worker_renders=worker_renders)
        except BaseException:  # a refused setting leaves no env open
            rendering.close()
            raise
    else:
        venv = vec_class([make_env for _ in range(n_envs)])
    venv.seed(seed)
    venv = VecMonitor(venv)
    if reward is not None and defer_reward:
        normalize_reward = False
    if normalize_obs or normalize_reward:
        venv = VecNormalize(venv, norm_obs=normalize_obs, norm_reward=normalize_reward, gamma=gamma)
    return venv


class ReturnNormalizer:
    """VecNormalize's reward scaling, applied to a rollout's rewards after the fact: each reward is
    divided by the running std of the discounted return (then clipped), updated step by step in
    the order VecNormalize would have seen them."""

    def __init__(self, n_envs: int, gamma: float, clip: float = 10.0, epsilon: float = 1e-8):
        self.rms = RunningMeanStd(shape=())
        self.returns = np.zeros(n_envs)
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon

    def __call__(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        normalized = np.empty_like(rewards)
        for t, (reward, done) in enumerate(zip(rewards, dones)):
            self.returns = self.returns * self.gamma + reward
            self.rms.update(self.returns)
            normalized[t] = np.clip(reward / np.sqrt(self.rms.var + self.epsilon), -self.clip, self.clip)
            self.returns[done] = 0.0
        return normalized


class LearnedRewardRolloutBuffer(RolloutBuffer):
    """A rollout buffer that adds the learned reward of the whole rollout, computed in one go by a
    deferred :class:`LearnedRewardVecEnv`, just before PPO computes returns and advantages (the
    only place PPO reads rewards). The env's rewards were zeros, so what is already in the buffer
    is SB3's bootstrap of time-limit truncations, to which the learned reward adds.

    ``episode_returns`` holds the learned returns of the episodes that ended in the rollout (in
    the order they ended), for :class:`TrainingProgress` to report as ``rollout/ep_rew_mean``."""

    learned_reward_env: LearnedRewardVecEnv | None = None
    normalizer: ReturnNormalizer | None = None

    def attach(self, learned_reward_env: LearnedRewardVecEnv, normalizer: ReturnNormalizer | None,
               reward_threads: int = 0) -> None:
        self.learned_reward_env, self.normalizer = learned_reward_env, normalizer
        self.reward_threads = reward_threads
        self._running_returns = np.zeros(self.n_envs)
        self.episode_returns: list[float] = []

    def compute_returns_and_advantage(self, last_values: torch.Tensor, dones: np.ndarray) -> None:
        if self.learned_reward_env is None:
            raise RuntimeError("LearnedRewardRolloutBuffer: attach() a deferred LearnedRewardVecEnv first")
        with torch_threads(self.reward_threads):
            rewards, step_dones = self.learned_reward_env.rollout_rewards()
        if rewards.shape != self.rewards.shape:
            raise RuntimeError(
                f"the learned-reward env recorded {rewards.shape[0]} steps of {rewards.shape[1]} envs, the "
                f"rollout has {self.rewards.shape}: step that env only through PPO's rollouts"
            )
        self.episode_returns = []
        for reward, done in zip(rewards, step_dones):
            self._running_returns += reward
            self.episode_returns.extend(self._running_returns[done].tolist())
            self._running_returns[done] = 0.0
        self.rewards += self.normalizer(rewards, step_dones) if self.normalizer is not None else rewards
        super().compute_returns_and_advantage(last_values, dones)


def observation_normalizer(venv: VecEnv) -> RunningMeanStd | None:
    return copy.deepcopy(venv.obs_rms) if isinstance(venv, VecNormalize) and venv.norm_obs else None


def normalize(obs: np.ndarray, obs_rms: RunningMeanStd | None, clip: float = 10.0) -> np.ndarray:
    """What VecNormalize(training=False) does to observations."""
    if obs_rms is None:
        return obs
    return np.clip((obs - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -clip, clip).astype(np.float32)


# ---- evaluation --------------------------------------------------------------------------------
def evaluate_success(policy, make_env: Callable[[], gym.Env], obs_rms: RunningMeanStd | None,
                     n_episodes: int, seed: int, n_envs: int = 4) -> dict[str, float]:
    """Deterministic policy on fresh envs: success rate (the env's ``is_success`` when the episode
    ends), mean true return and episode length over exactly ``n_episodes`` episodes.

    The evaluation env is the training env without the learned reward: the policy sees the same
    normalised observations, and the reward plays no part in its actions."""
    n_envs = max(1, min(n_envs, n_episodes))
    venv = DummyVecEnv([make_env for _ in range(n_envs)])
    venv.seed(seed)
    # episodes per env fixed in advance, so short episodes do not bias the sample
    targets = np.array([(n_episodes + i) // n_envs for i in range(n_envs)])
    counts = np.zeros(n_envs, dtype=int)
    returns, lengths = np.zeros(n_envs), np.zeros(n_envs, dtype=int)
    successes, episode_returns, episode_lengths = [], [], []
    obs = venv.reset()
    while (counts < targets).any():
        actions, _ = policy.predict(normalize(obs, obs_rms), deterministic=True)
        obs, rewards, dones, infos = venv.step(actions)
        returns += rewards
        lengths += 1
        for i in np.flatnonzero(dones):
            if counts[i] < targets[i]:
                successes.append(bool(infos[i].get("is_success", False)))
                episode_returns.append(returns[i])
                episode_lengths.append(lengths[i])
                counts[i] += 1
            returns[i], lengths[i] = 0.0, 0
    venv.close()
    return {
        "success_rate": float(np.mean(successes)),
        "true_return": float(np.mean(episode_returns)),
        "episode_length": float(np.mean(episode_lengths)),
        "episodes": len(successes),
    }


class TrainingProgress(BaseCallback):
    """Logs the true return beside the learned one and records the success-vs-steps curve.

    Each rollout: ``rollout/ep_true_rew_mean`` (the env's return of the episodes that ended, last
    100) and one curve row ``{steps, train_success_rate, train_true_return}``; every ``eval_every``
    steps also a deterministic evaluation (``eval_success_rate``)."""

    def __init__(self, make_env: Callable[[], gym.Env] | None = None, eval_every: int = 0,
                 eval_episodes: int = 50, seed: int = 0):
        super().__init__()
        self.make_env, self.eval_every, self.eval_episodes, self.seed = make_env, eval_every, eval_episodes, seed
        self.curve: list[dict] = []
        self._true_returns: list[float] = []
        self._successes: list[bool] = []
        self._next_eval = eval_every

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"]):
            if not done:
                continue
            true_return = info.get("episode_true_return", info.get("episode", {}).get("r"))
            if true_return is not None:
                self._true_returns.append(float(true_return))
            self._successes.append(bool(info.get("is_success", False)))
        return True

    def _on_rollout_end(self) -> None:
        learned = getattr(self.model.rollout_buffer, "episode_returns", None)
        if learned:
            # deferred learned reward: the monitor saw zeros; give its episode records the learned
            # returns (the same episodes, in the same order), which SB3 logs as rollout/ep_rew_mean
            records = list(self.model.ep_info_buffer)[-len(learned):]
            for record, value in zip(records, learned[-len(records):]):
                record["r"] = value
        row = {"steps": int(self.num_timesteps)}
        if self._successes:
            row["train_success_rate"] = float(np.mean(self._successes))
        if self._true_returns:
            row["train_true_return"] = float(np.mean(self._true_returns))
            self.logger.record("rollout/ep_true_rew_mean", float(np.mean(self._true_returns[-100:])))
        if self.eval_every and self.make_env is not None and self.num_timesteps >= self._next_eval:
            result = evaluate_success(self.model, self.make_env, observation_normalizer(self.training_env),
                                      self.eval_episodes, seed=self.seed + 10_000)
            row["eval_success_rate"] = result["success_rate"]
            self.logger.record("eval/success_rate", result["success_rate"])
            self._next_eval += self.eval_every
        self.curve.append(row)
        self._true_returns, self._successes = self._true_returns[-100:], []


class EntropySchedule(BaseCallback):
    """Sets PPO's entropy coefficient before each update from the env steps so far
    (:meth:`PPOSettings.ent_coef_at`), and logs it as ``train/ent_coef``. A function of the step
    count only, so a training paused and resumed follows the same schedule."""

    def __init__(self, settings: PPOSettings):
        super().__init__()
        self.settings = settings

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.model.ent_coef = self.settings.ent_coef_at(self.num_timesteps)
        self.logger.record("train/ent_coef", self.model.ent_coef)


# ---- behavioural cloning -----------------------------------------------------------------------
def observations_from_states(states: np.ndarray, target: int, n_joints: int = 2) -> np.ndarray:
    """Policy observations for goal ``target`` from stored states (``MultiReacherEnv.get_state``
    layout: angles, velocities, fingertip x y, target x y per target); mirrors the env's
    ``_observation`` (a test checks the two agree)."""
    states = np.asarray(states, dtype=np.float64)
    angles, velocities = states[:, :n_joints], states[:, n_joints : 2 * n_joints]
    fingertip = states[:, 2 * n_joints : 2 * n_joints + 2]
    goal = states[:, 2 * n_joints + 2 + 2 * target : 2 * n_joints + 4 + 2 * target]
    columns = [goal, fingertip - goal, np.cos(angles[:, :1]), np.sin(angles[:, :1]), velocities[:, :1]]
    for j in range(1, n_joints):
        columns += [angles[:, j : j + 1], velocities[:, j : j + 1]]
    return np.concatenate(columns, axis=1).astype(np.float32)


def behavior_clone(model: PPO, observations: np.ndarray, actions: np.ndarray, epochs: int,
                   lr: float, batch_size: int, seed: int) -> float:
    """Regress the policy's mean action onto the demo's actions (already-normalised observations).

    Only the mean is fitted (MSE), not the log-std: PPO keeps its initial exploration noise."""
    policy = model.policy
    device = policy.device
    x = torch.as_tensor(observations, dtype=torch.float32, device=device)
    y = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32, device=device)
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    params += list(policy.features_extractor.parameters()) + list(policy.pi_features_extractor.parameters())
    optimizer = torch.optim.Adam({id(p): p for p in params}.values(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    loss = torch.tensor(float("nan"))
    policy.set_training_mode(True)
    for _ in range(epochs):
        for batch in torch.randperm(len(x), generator=generator).split(batch_size):
            features = policy.extract_features(x[batch], policy.pi_features_extractor)
            mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
            loss = torch.nn.functional.mse_loss(mean, y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    policy.set_training_mode(False)
    return float(loss.detach())


def demo_subtask_pairs(task: dict, subtask: int) -> tuple[np.ndarray, np.ndarray]:
    """The demo's (observation, action) pairs of one subtask, from ``task["demo_states"]``,
    ``task["demo_actions"]`` and ``task["demo_labels"]`` (colour ids per frame)."""
    missing = [k for k in ("demo_states", "demo_actions", "demo_labels") if k not in task]
    if missing:
        raise ValueError(f"behavioural cloning needs the demo's state-action pairs; the task lacks {missing}")
    labels = np.asarray(task["demo_labels"])
    mask = labels == task["subtask_colors"][subtask]
    states, actions = np.asarray(task["demo_states"])[mask], np.asarray(task["demo_actions"])[mask]
    if len(states) == 0:
        raise ValueError(f"the demo has no frames of subtask {subtask}")
    obs = observations_from_states(states, subtask_target(task, subtask), int(task.get("n_joints", 2)))
    return obs, actions


# ---- training ----------------------------------------------------------------------------------
@dataclass
class PPORun:
    model: PPO
    obs_rms: RunningMeanStd | None
    curve: list[dict]
    wall_s: float
    steps_per_s: float
    evaluation: dict = field(default_factory=dict)
    # with restarts: each restart's seed and training return, and which one was kept
    restarts: list[dict] = field(default_factory=list)

    @property
    def training_return(self) -> float:
        """Mean return of the last (up to 100) training episodes under the reward PPO trains on."""
        return _training_return(self.model)


def _training_return(model: PPO) -> float:
    episodes = list(model.ep_info_buffer or [])
    return float(np.mean([e["r"] for e in episodes])) if episodes else float("-inf")


def sb3_logger(output_dir: str | Path | None) -> Logger:
    """CSV in ``output_dir`` or no output at all; never SB3's default temp folder."""
    if output_dir is None:
        return Logger(folder=None, output_formats=[])
    return configure(str(output_dir), ["csv"])


def train_ppo(settings: PPOSettings, make_env: Callable[[], gym.Env], reward: LearnedReward | None = None,
              output_dir: str | Path | None = None, bc_pairs: tuple[np.ndarray, np.ndarray] | None = None,
              evaluate: bool = True) -> PPORun:
    """Train one policy; ``reward=None`` is the ground-truth-reward condition. Evaluates
    ``settings.eval_episodes`` episodes at the end (when ``evaluate``) and writes ``curve.csv``.

    With ``settings.restarts`` > 1, each restart trains in ``output_dir/restart_<i>`` with seed
    ``settings.seed + i``; the one with the highest :attr:`PPORun.training_return` is kept,
    evaluated and saved in ``output_dir``, and ``restarts.json`` there lists them all. With
    ``settings.restart_select_at``, the restarts are compared at that many steps, and only the
    kept one trains on to ``total_timesteps``."""
    with torch_threads(settings.torch_threads), caller_random_state_kept():
        if settings.restarts == 1:
            return _train_ppo(settings, make_env, reward, output_dir, bc_pairs, evaluate)
        return _best_of_restarts(settings, make_env, reward, output_dir, bc_pairs, evaluate)


def global_random_state() -> tuple:
    """The global generators' states: torch's, CUDA's (every device), numpy's and Python's."""
    cuda_states = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
    return torch.get_rng_state(), cuda_states, np.random.get_state(), random.getstate()


def set_global_random_state(state: tuple) -> None:
    torch_state, cuda_states, numpy_state, python_state = state
    torch.set_rng_state(torch_state)
    if cuda_states:
        torch.cuda.set_rng_state_all(cuda_states)
    np.random.set_state(numpy_state)
    random.setstate(python_state)


@contextmanager
def caller_random_state_kept():
    """The global generators and cuDNN's flags as the block found them: SB3 reseeds every global
    generator when it builds a PPO (and on CUDA makes cuDNN deterministic), which would change
    the rest of a training that runs PPO in between (``PPOEvaluation(every_n_epochs=...)``)."""
    state = global_random_state()
    cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    try:
        yield
    finally:
        set_global_random_state(state)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = cudnn


@contextmanager
def torch_threads(threads: int):
    """torch's CPU thread count set to ``threads`` inside the block (0: left as it is), restored after."""
    before = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _best_of_restarts(settings, make_env, reward, output_dir, bc_pairs, evaluate) -> PPORun:
    select_at = settings.restart_select_at or settings.total_timesteps
    trainings = []

    def finish(training: _PPOTraining) -> PPORun:
        return _evaluate_and_save(training.finish(), training.settings, make_env, training.output_dir, evaluate=False)

    try:
        for i in range(settings.restarts):
            restart = replace(settings, seed=settings.seed + i, restarts=1)
            folder = Path(output_dir) / f"restart_{i}" if output_dir is not None else None
            trainings.append(_PPOTraining(restart, make_env, reward, folder, bc_pairs))
            trainings[-1].learn_to(select_at)
        returns = [training.training_return for training in trainings]
        kept = max(range(len(trainings)), key=lambda i: returns[i])
        # the others are saved and their envs closed before the kept one trains on
        for i, training in enumerate(trainings):
            if i != kept:
                finish(training)
        trainings[kept].learn_to(settings.total_timesteps)
        best = finish(trainings[kept])
    finally:  # on an error too: no env (or embedding worker) is left open
        for training in trainings:
            training.close()
    best.restarts = [{"seed": settings.seed + i, "training_return": returns[i],
                      "steps": int(training.model.num_timesteps), "kept": i == kept}
                     for i, training in enumerate(trainings)]
    if output_dir is not None:
        runs.atomic_write_text(Path(output_dir) / "restarts.json", json.dumps(best.restarts, indent=2) + "\n")
    return _evaluate_and_save(best, settings, make_env, output_dir, evaluate)


def _train_ppo(settings, make_env, reward, output_dir, bc_pairs, evaluate) -> PPORun:
    training = _PPOTraining(settings, make_env, reward, output_dir, bc_pairs)
    try:
        training.learn_to(settings.total_timesteps)
        run = training.finish()
    finally:  # on an error too: no env (or embedding worker) is left open
        training.close()
    return _evaluate_and_save(run, settings, make_env, output_dir, evaluate)


class _PPOTraining:
    """One PPO policy in training (its model, envs and progress callback), which can pause and go on.

    Between :meth:`learn_to` calls it keeps the global random streams it draws from (torch's, on
    the CPU and any GPU, numpy's and Python's: action noise, minibatch order), so a training paused
    while another trains goes on exactly as if it had never stopped."""

    def __init__(self, settings: PPOSettings, make_env, reward, output_dir, bc_pairs):
        self.settings, self.output_dir = settings, output_dir
        defer = reward is not None and settings.reward_batching == "rollout"
        self.venv = make_vec_env(make_env, settings.n_envs, reward, settings.seed, settings.normalize_obs,
                                 settings.normalize_reward, settings.gamma, settings.vec_env, defer_reward=defer,
                                 joint_speed_cost=settings.joint_speed_cost, embed_ahead=settings.embed_ahead,
                                 embed_worker=settings.embed_worker,
                                 embed_threads=settings.reward_threads or settings.torch_threads,
                                 embed_chunk=settings.embed_chunk, worker_renders=settings.worker_renders)
        self._closed = False
        try:
            self.model = self._model(settings, self.venv, defer, output_dir, bc_pairs)
        except BaseException:  # a failed start leaves no env (or embedding worker) open
            self.close()
            raise
        self.progress = TrainingProgress(make_env, settings.curve_every, settings.curve_episodes, settings.seed)
        self.callbacks = [self.progress] + ([EntropySchedule(settings)] if settings.ent_coef_final is not None else [])
        self.wall_s = 0.0
        self._random_state = None

    @staticmethod
    def _model(settings: PPOSettings, venv: VecEnv, defer: bool, output_dir, bc_pairs) -> PPO:
        """SB3's PPO on ``venv``, its logger set and, with ``bc_pairs``, warm-started on them."""
        model = PPO(
            "MlpPolicy",
            venv,
            rollout_buffer_class=LearnedRewardRolloutBuffer if defer else None,
            n_steps=settings.n_steps,
            batch_size=settings.batch_size,
            n_epochs=settings.n_epochs,
            gamma=settings.gamma,
            gae_lambda=settings.gae_lambda,
            ent_coef=settings.ent_coef,
            learning_rate=settings.learning_rate,
            clip_range=settings.clip_range,
            policy_kwargs={"net_arch": {"pi": list(settings.net_arch), "vf": list(settings.net_arch)},
                           "activation_fn": torch.nn.Tanh},
            device=settings.device,
            seed=settings.seed,
            verbose=0,
        )
        if defer:
            normalizer = ReturnNormalizer(settings.n_envs, settings.gamma) if settings.normalize_reward else None
            model.rollout_buffer.attach(unwrap_vec_wrapper(venv, LearnedRewardVecEnv), normalizer,
                                        settings.reward_threads)
        model.set_logger(sb3_logger(output_dir))
        if bc_pairs is not None and settings.bc_epochs > 0:
            observations, actions = bc_pairs
            if isinstance(venv, VecNormalize) and venv.norm_obs:
                venv.obs_rms.update(observations)  # start the statistics from the demo
                observations = normalize(observations, venv.obs_rms)
            behavior_clone(model, observations, actions, settings.bc_epochs, settings.bc_lr,
                           settings.bc_batch_size, settings.seed)
        return model

    def learn_to(self, steps: int) -> None:
        """Train on until ``steps`` env steps in all (whole rollouts: it may pass them by one)."""
        remaining = steps - self.model.num_timesteps
        if remaining <= 0:
            return
        if self._random_state is not None:
            set_global_random_state(self._random_state)
        start = time.perf_counter()
        self.model.learn(total_timesteps=remaining, callback=CallbackList(self.callbacks), progress_bar=self.settings.progress_bar,
                         reset_num_timesteps=self.model.num_timesteps == 0)
        self.wall_s += time.perf_counter() - start
        self._random_state = global_random_state()

    @property
    def training_return(self) -> float:
        return _training_return(self.model)

    def finish(self) -> PPORun:
        run = PPORun(self.model, observation_normalizer(self.venv), self.progress.curve, self.wall_s,
                     self.model.num_timesteps / max(self.wall_s, 1e-9))
        self.close()
        return run

    def close(self) -> None:
        """Closes the envs (and any embedding worker); again: nothing."""
        if not self._closed:
            self._closed = True
            self.venv.close()


def final_evaluation(policy, make_env: Callable[[], gym.Env], obs_rms: RunningMeanStd | None,
                     n_episodes: int, ppo_seed: int) -> dict[str, float]:
    """The evaluation that ends a PPO run of seed ``ppo_seed`` (:func:`evaluate_success` on the
    episodes of ``ppo_seed + EVALUATION_SEED_OFFSET``); the same for a policy loaded back."""
    return evaluate_success(policy, make_env, obs_rms, n_episodes, seed=ppo_seed + EVALUATION_SEED_OFFSET)


def _evaluate_and_save(run: PPORun, settings: PPOSettings, make_env, output_dir, evaluate: bool) -> PPORun:
    """The end of a training: ``settings.eval_episodes`` evaluation episodes (when ``evaluate``),
    then ``curve.csv`` and the policy in ``output_dir``."""
    if evaluate and settings.eval_episodes > 0:
        run.evaluation = final_evaluation(run.model, make_env, run.obs_rms, settings.eval_episodes, settings.seed)
    if output_dir is not None:
        write_curve(run.curve, Path(output_dir) / "curve.csv")
        save_policy(run, Path(output_dir))
    return run


def save_policy(run: PPORun, directory: Path) -> None:
    """``policy.zip`` (SB3) and ``obs_rms.pkl`` (the observation statistics the policy expects)."""
    # SB3 would add ".zip" to a temporary name without it
    with runs.atomic_file(directory / "policy.zip", suffix=".zip") as tmp:
        run.model.save(tmp)
    with runs.atomic_file(directory / "obs_rms.pkl") as tmp, open(tmp, "wb") as f:
        pickle.dump(run.obs_rms, f)


def load_policy(directory: str | Path, device: str = "cpu") -> tuple[PPO, RunningMeanStd | None]:
    """What :func:`save_policy` wrote: the PPO model and its observation statistics."""
    directory = Path(directory)
    if not (directory / "policy.zip").is_file():
        raise FileNotFoundError(f"{directory}: no policy.zip (written by lfo.rl.ppo.train_ppo with an output_dir)")
    with open(directory / "obs_rms.pkl", "rb") as f:
        obs_rms = pickle.load(f)
    return PPO.load(directory / "policy.zip", device=device), obs_rms


def write_curve(curve: list[dict], path: Path) -> None:
    columns = sorted({k for row in curve for k in row}, key=lambda k: (k != "steps", k))
    with runs.atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(curve)


def read_curve(path: str | Path) -> list[dict]:
    """The rows :func:`write_curve` wrote (``path``: a ``curve.csv`` or the policy folder holding
    one); unmeasured cells are None."""
    path = Path(path)
    if path.is_dir():
        path = path / "curve.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no success curve (train_ppo writes curve.csv beside policy.zip)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "steps" not in rows[0]:
        raise ValueError(f"{path}: expected a header starting with 'steps' and at least one row")
    return [{key: (float(value) if value not in ("", None) else None) for key, value in row.items()} for row in rows]


def settings_dict(settings: PPOSettings) -> dict:
    values = asdict(settings)
    values["net_arch"] = list(values["net_arch"])
    return values
