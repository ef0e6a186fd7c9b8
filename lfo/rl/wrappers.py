"""The learned reward in RL: render every step, reward = progress of g, true reward kept in ``info``.

Two wrappers share one bookkeeping class (:class:`ProgressTracker`):

- :class:`LearnedRewardWrapper` (``gymnasium.Wrapper``): one env, for use outside SB3 and for
  ``check_env``;
- :class:`LearnedRewardVecEnv` (SB3 ``VecEnvWrapper``): every sub-env's frame goes through g in
  ONE batch per step, or (``defer=True``, what PPO uses) the frames of a whole rollout go through
  g in a few batches of 1 024 at its end (``embed_ahead``: in a worker thread or process as each
  chunk of ``embed_chunk`` frames fills, :class:`EmbeddingWorker`): on a CPU, g on one small frame
  is mostly per-call overhead. With ``worker_renders`` the worker process renders the frames too,
  from each step's scene (:meth:`lfo.envs.reacher.MultiReacherEnv.scene`), so the main process
  neither renders nor sends images.

Per step: R_t from the embeddings of o_0 (the episode's first frame), o_t and o_{t+1}
(:meth:`LearnedReward.step_rewards`); o_t's is remembered from the previous step, so each step
embeds one frame per env.
``info["true_reward"]`` holds the env's own reward of the step; at the end of an episode
``info["episode_true_return"]`` holds its sum (the env's return, for logging beside the learned one).
With ``joint_speed_cost`` c > 0 (beyond the paper), each step's reward also loses c · Σ θ̇², the
squared joint speeds after the step: the arm has no damping, so a spin costs nothing to keep up, and
policies on the learned reward have learned to swing joint 0 through the goal round after round.

Wrapping order for PPO (:func:`lfo.rl.ppo.make_vec_env`)::

    VecNormalize(obs only)( VecMonitor( LearnedRewardVecEnv( DummyVecEnv([RenderFrame(TimeLimit(env))]) ) ) )

Per step, the learned reward is applied *before* the monitor sees the reward, so
``rollout/ep_rew_mean`` is the learned return PPO optimises. Deferred (PPO's default), the monitor
sees zeros and :class:`lfo.rl.ppo.TrainingProgress` writes the learned returns into SB3's episode
records. The true return is logged beside it as ``rollout/ep_true_rew_mean``.
"""

from __future__ import annotations

import copy
import multiprocessing
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from lfo.envs.reacher import observation_joint_velocities
from lfo.models.components.reward_net import LearnedReward
from lfo.rl import embedding_process


class ProgressTracker:
    """Per env: the embeddings of the episode's first frame o_0 and of its latest frame o_t."""

    def __init__(self, reward: LearnedReward, n_envs: int):
        self.reward = reward
        self.n_envs = int(n_envs)
        self.anchors: torch.Tensor | None = None
        self.last: torch.Tensor | None = None

    def start(self, frames: np.ndarray, indices: np.ndarray | None = None) -> None:
        """New episodes begin at ``frames`` (B, H, W, 3) for envs ``indices`` (all when None)."""
        anchors = self.reward.embed_frames(frames)
        if indices is None or self.anchors is None:
            if indices is not None and len(indices) != self.n_envs:
                raise RuntimeError("the first start() must cover every env")
            self.anchors, self.last = anchors, anchors.clone()
        else:
            rows = torch.as_tensor(indices, device=self.anchors.device)
            self.anchors[rows] = anchors
            self.last[rows] = anchors

    def advance(self, frames: np.ndarray) -> np.ndarray:
        """Frames after this step (n_envs, H, W, 3) -> learned rewards (n_envs,) float32."""
        if self.anchors is None:
            raise RuntimeError("reset() the environment before step()")
        embeddings = self.reward.embed_frames(frames)
        rewards = self.reward.step_rewards(self.anchors, self.last, embeddings)
        self.last = embeddings
        return rewards.cpu().numpy().astype(np.float32)


class RenderFrame(gym.Wrapper):
    """Renders after every reset and step and keeps the images as ``reset_frame`` / ``step_frame``;
    with ``scenes=True`` it keeps the env's ``scene()`` as ``reset_scene`` / ``step_scene`` instead,
    for a worker to render (``LearnedRewardVecEnv(worker_renders=True)``).

    Inside a vector env, ``step_frame`` keeps the *terminal* frame of an episode, which the
    auto-reset would otherwise replace by the next episode's first frame (``reset_frame``) before
    anyone could render it. Attributes rather than ``info``: SB3 deep-copies every info dict."""

    reset_frame: np.ndarray | None = None
    step_frame: np.ndarray | None = None
    reset_scene: np.ndarray | None = None
    step_scene: np.ndarray | None = None

    def __init__(self, env: gym.Env, scenes: bool = False):
        super().__init__(env)
        if scenes:  # checked here: in a SubprocVecEnv, asking a sub-env for what it lacks ends its process
            missing = [f"{name}()" for name in ("scene", "scene_renderer") if not callable(getattr(env.unwrapped, name, None))]
            if missing:
                raise ValueError(f"RenderFrame(scenes=True): {type(env.unwrapped).__name__} has no {' or '.join(missing)} "
                                 "(a worker renders its scenes: lfo.envs.reacher.MultiReacherEnv has both)")
        self.scenes = bool(scenes)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.scenes:
            self.reset_scene = self.env.unwrapped.scene()
        else:
            self.reset_frame = self.env.render()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.scenes:
            self.step_scene = self.env.unwrapped.scene()
        else:
            self.step_frame = self.env.render()
        return obs, reward, terminated, truncated, info


def _check_renders(render_mode) -> None:
    if render_mode != "rgb_array":
        raise ValueError(f"the learned reward needs frames: build the env with render_mode='rgb_array', got {render_mode!r}")


class LearnedRewardWrapper(gym.Wrapper):
    """One env: the env's reward replaced by the learned reward (the env's own in ``info``)."""

    def __init__(self, env: gym.Env, reward: LearnedReward):
        super().__init__(env)
        _check_renders(env.render_mode)
        self.tracker = ProgressTracker(reward, n_envs=1)
        self._true_return = 0.0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.tracker.start(self.env.render()[None])
        self._true_return = 0.0
        return obs, info

    def step(self, action):
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        reward = float(self.tracker.advance(self.env.render()[None])[0])
        self._true_return += float(true_reward)
        info["true_reward"] = float(true_reward)
        if terminated or truncated:
            info["episode_true_return"] = self._true_return
        return obs, reward, terminated, truncated, info


EMBED_WORKERS = ("thread", "process")
ROLLOUT_CHUNK = 1024  # frames per call of g on a rollout's frames at its end (and, by default, ahead)


class EmbeddingWorker:
    """Embeds chunks of a rollout's frames with g while the rollout goes on (``ppo.embed_ahead``).

    - ``thread``: a worker thread of this process. g's convs release the GIL, but the worker's
      Python between them waits for it while the env and the policy step;
    - ``process``: a spawned process with its own GIL and a CPU copy of the reward (made here, so
      a reward on a GPU works too; its embeddings are moved back to the reward's device). Each
      chunk's frames travel there pickled (12 MB per 1 024 frames of 64×64); its embeddings come back.
      With ``make_renderer`` (a picklable constructor of an env with ``render_scene``, such as
      :meth:`lfo.envs.reacher.MultiReacherEnv.scene_renderer`'s), chunks are scenes, which the
      process renders before embedding: the render, too, leaves the main process. What runs there
      is :mod:`lfo.rl.embedding_process`.

    :meth:`submit` returns a future of the chunk's embeddings (a tensor or an array)."""

    def __init__(self, reward: LearnedReward, kind: str = "thread", threads: int = 1,
                 make_renderer: Callable[[], gym.Env] | None = None):
        if kind not in EMBED_WORKERS:
            raise ValueError(f"embedding worker: expected one of {EMBED_WORKERS}, got {kind!r}")
        if make_renderer is not None and kind != "process":
            # a pybullet render holds the GIL: in a thread it would not run beside the env
            raise ValueError(f"a worker that renders (ppo.worker_renders) must be a process, got {kind!r}")
        self.reward, self.kind = reward, kind
        self.renders = make_renderer is not None
        if kind == "thread":
            self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lfo-reward")
            return
        # spawn, not fork: a forked child of a process with torch's threads (or CUDA) can deadlock
        self.executor = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=embedding_process.start,
                                            initargs=(copy.deepcopy(reward).cpu(), threads, make_renderer))
        # start it now (seconds: it imports torch), while PPO is set up, not at the first chunk
        self._started: Future | None = self.executor.submit(int)

    def submit(self, frames: np.ndarray) -> Future:
        if self.kind == "thread":
            return self.executor.submit(self.reward.embed_frames, frames)
        if self._started is not None and self._started.done():  # never waits for the start-up
            error, self._started = self._started.exception(), None
            if error is not None:
                raise RuntimeError("the embedding worker process did not start (ppo.embed_worker=process); "
                                   "its own error is above, on its stderr") from error
        return self.executor.submit(embedding_process.embed, frames)

    def close(self) -> None:
        # a process takes seconds to tear torch down: let it, without holding up the caller
        self.executor.shutdown(wait=self.kind == "thread", cancel_futures=True)


class RolloutFrames:
    """The frames of the steps since the last :meth:`LearnedRewardVecEnv.rollout_rewards`, with, per
    step and env, which stored frames are its o_0, o_t and o_{t+1}: enough to compute every reward
    of a rollout in a few large batches of ``chunk`` frames instead of one call of g per step.

    With a ``worker`` (:class:`EmbeddingWorker`), each full chunk is embedded there as soon as it is
    recorded, while the rollout goes on: g then runs on a second CPU core beside the env and the
    policy, and only the last, partial chunk is left for the end. A worker that renders gets
    scenes, not frames (what ``frames`` then holds), and the last chunk too."""

    def __init__(self, first_frames: np.ndarray, reward: LearnedReward, chunk: int = ROLLOUT_CHUNK,
                 worker: EmbeddingWorker | None = None):
        n_envs = len(first_frames)
        self.reward, self.chunk, self.worker = reward, chunk, worker
        self.frames: list[np.ndarray] = []
        self.embedded: list[Future] = []  # the worker's embeddings of frames[:len(embedded) * chunk]
        self.anchor = np.arange(n_envs)  # index of each env's o_0
        self.last = np.arange(n_envs)  # index of each env's latest frame
        self.steps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (anchor, before, after)
        self.dones: list[np.ndarray] = []
        self.costs: list[np.ndarray] = []  # per step, what is subtracted from the learned reward
        self._append(first_frames)

    def _append(self, frames: np.ndarray) -> np.ndarray:
        start = len(self.frames)
        self.frames.extend(frames)
        done = len(self.embedded) * self.chunk
        if self.worker is not None and len(self.frames) - done >= self.chunk:
            self.embedded.append(self.worker.submit(np.stack(self.frames[done : done + self.chunk])))
        return np.arange(start, start + len(frames))

    def step(self, step_frames: np.ndarray, dones: np.ndarray, reset_frames: np.ndarray | None,
             costs: np.ndarray | None = None) -> None:
        after = self._append(step_frames)
        self.steps.append((self.anchor.copy(), self.last.copy(), after))
        self.dones.append(dones.copy())
        self.costs.append(np.zeros(len(dones), np.float32) if costs is None else costs)
        self.last = after.copy()
        finished = np.flatnonzero(dones)
        if finished.size:
            new = self._append(reset_frames)
            self.anchor[finished] = new
            self.last[finished] = new

    def rewards(self) -> tuple[np.ndarray, np.ndarray]:
        """``(T, n_envs)`` rewards and dones of the recorded steps; keeps only what the next steps need."""
        if not self.steps:
            n_envs = len(self.anchor)
            return np.zeros((0, n_envs), np.float32), np.zeros((0, n_envs), bool)
        done = len(self.embedded) * self.chunk
        unsent = [np.stack(self.frames[i : i + self.chunk]) for i in range(done, len(self.frames), self.chunk)]
        rest = []
        if self.worker is not None and self.worker.renders:  # scenes: only the worker can render them
            self.embedded += [self.worker.submit(scenes) for scenes in unsent]
        else:  # embedded here first, so they overlap the worker's last chunk
            rest = [self.reward.embed_frames(frames) for frames in unsent]
        device = self.reward.device
        embeddings = torch.cat([torch.as_tensor(future.result(), device=device) for future in self.embedded] + rest)
        anchor, before, after = (torch.as_tensor(np.stack(column), device=embeddings.device) for column in zip(*self.steps))
        rewards = self.reward.step_rewards(embeddings[anchor], embeddings[before], embeddings[after]).cpu().numpy()
        rewards = (rewards - np.stack(self.costs)).astype(np.float32)
        dones = np.stack(self.dones)
        keep = np.unique(np.concatenate([self.anchor, self.last]))
        remap = {int(old): new for new, old in enumerate(keep)}
        self.frames, self.embedded = [self.frames[i] for i in keep], []
        self.anchor = np.array([remap[int(i)] for i in self.anchor])
        self.last = np.array([remap[int(i)] for i in self.last])
        self.steps, self.dones, self.costs = [], [], []
        return rewards, dones


def _check_render_frames(venv: VecEnv, worker_renders: bool) -> None:
    """Every sub-env in a RenderFrame that keeps scenes exactly when the worker renders them.

    Asked with ``env_is_wrapped`` first: in a ``SubprocVecEnv`` an attribute a sub-env lacks would end
    its process, not raise here."""
    if not all(venv.env_is_wrapped(RenderFrame)):
        raise ValueError("LearnedRewardVecEnv: wrap each sub-env in lfo.rl.wrappers.RenderFrame")
    scenes = venv.get_attr("scenes")
    if any(bool(kept) != worker_renders for kept in scenes):
        raise ValueError(f"LearnedRewardVecEnv(worker_renders={worker_renders}) needs its sub-envs in "
                         f"RenderFrame(scenes={worker_renders}), got scenes={list(scenes)}")


class LearnedRewardVecEnv(VecEnvWrapper):
    """Vector env: the learned reward of all sub-envs computed in one batch per step, or, with
    ``defer=True``, for a whole rollout at once.

    Deferred, :meth:`step_wait` returns zero rewards and keeps the frames; whoever needs the
    rewards (PPO, before its advantages: :class:`lfo.rl.ppo.LearnedRewardRolloutBuffer`) calls
    :meth:`rollout_rewards`. The sub-envs must be wrapped in :class:`RenderFrame` (so each step's
    frame, the terminal one included, is at hand after the step). With ``embed_ahead`` (deferred
    only) the frames are embedded during the rollout, ``embed_chunk`` at a time (without it: the
    rollout's end alone, :data:`ROLLOUT_CHUNK` at a time), by an :class:`EmbeddingWorker` of kind
    ``embed_worker`` with ``embed_threads`` torch threads (a process's own; a thread shares this
    process's count). With ``worker_renders`` (a worker process only) that process renders them too,
    from the sub-envs' scenes: wrap them in ``RenderFrame(scenes=True)``."""

    def __init__(self, venv: VecEnv, reward: LearnedReward, defer: bool = False, joint_speed_cost: float = 0.0,
                 embed_ahead: bool = False, embed_chunk: int = ROLLOUT_CHUNK, embed_worker: str = "thread",
                 embed_threads: int = 1, worker_renders: bool = False):
        super().__init__(venv)
        for render_mode in venv.get_attr("render_mode"):
            _check_renders(render_mode)
        if joint_speed_cost < 0:
            raise ValueError(f"joint_speed_cost: expected >= 0, got {joint_speed_cost}")
        if embed_ahead and not defer:
            raise ValueError("embed_ahead embeds a rollout's frames while it runs: it needs defer=True")
        if worker_renders and not embed_ahead:
            raise ValueError("worker_renders renders in the embedding worker: it needs embed_ahead=True")
        if int(embed_chunk) < 1:
            raise ValueError(f"embed_chunk: expected >= 1 frames, got {embed_chunk}")
        _check_render_frames(venv, worker_renders)
        self.reward = reward
        self.defer = bool(defer)
        self.view = "scene" if worker_renders else "frame"  # what the sub-envs' RenderFrame keeps
        self.embed_chunk = int(embed_chunk) if embed_ahead else ROLLOUT_CHUNK
        self.joint_speed_cost = float(joint_speed_cost)
        self.tracker = None if self.defer else ProgressTracker(reward, venv.num_envs)
        self.recorded: RolloutFrames | None = None
        self.true_returns = np.zeros(venv.num_envs)
        # last: after every check, so a refused setting leaves no process behind (RenderFrame(scenes=True)
        # checked that its env has a scene_renderer)
        make_renderer = venv.env_method("scene_renderer", indices=[0])[0] if worker_renders else None
        self.worker = EmbeddingWorker(reward, embed_worker, embed_threads, make_renderer) if embed_ahead else None

    def _frames(self, moment: str, indices: np.ndarray | None = None) -> np.ndarray:
        """The sub-envs' frames (or scenes) after the last ``moment``: "reset" or "step"."""
        frames = self.venv.get_attr(f"{moment}_{self.view}", indices=indices)
        if any(f is None for f in frames):
            raise RuntimeError(f"LearnedRewardVecEnv: a sub-env has no {moment}_{self.view} yet: reset() the vector env first")
        return np.stack(frames)

    def reset(self):
        obs = self.venv.reset()
        frames = self._frames("reset")
        if self.defer:
            self.recorded = RolloutFrames(frames, self.reward, self.embed_chunk, self.worker)
        else:
            self.tracker.start(frames)
        self.true_returns[:] = 0.0
        return obs

    def step_wait(self):
        obs, true_rewards, dones, infos = self.venv.step_wait()
        step_frames = self._frames("step")
        finished = np.flatnonzero(dones)
        # the sub-envs already auto-reset: their reset_frame is the new episode's first frame
        reset_frames = self._frames("reset", finished) if finished.size else None
        costs = self._speed_costs(obs, dones, infos) if self.joint_speed_cost else None
        if self.defer:
            if self.recorded is None:
                raise RuntimeError("reset() the environment before step()")
            self.recorded.step(step_frames, dones, reset_frames, costs)
            rewards = np.zeros(self.num_envs, dtype=np.float32)
        else:
            rewards = self.tracker.advance(step_frames)
            if costs is not None:
                rewards = rewards - costs
            if finished.size:
                self.tracker.start(reset_frames, finished)
        self.true_returns += true_rewards
        for i, info in enumerate(infos):
            info["true_reward"] = float(true_rewards[i])
            if dones[i]:
                info["episode_true_return"] = float(self.true_returns[i])
        self.true_returns[finished] = 0.0
        return obs, rewards, dones, infos

    def _speed_costs(self, obs: np.ndarray, dones: np.ndarray, infos: list[dict]) -> np.ndarray:
        # a finished episode's last observation is in its info: obs already holds the next episode's first
        after = np.array([info["terminal_observation"] if done else o for o, done, info in zip(obs, dones, infos)])
        return (self.joint_speed_cost * np.sum(observation_joint_velocities(after) ** 2, axis=-1)).astype(np.float32)

    def rollout_rewards(self) -> tuple[np.ndarray, np.ndarray]:
        """Deferred mode: ``(T, n_envs)`` learned rewards and dones of the steps since the last call."""
        if not self.defer or self.recorded is None:
            raise RuntimeError("rollout_rewards() needs LearnedRewardVecEnv(defer=True) after reset()")
        return self.recorded.rewards()

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        super().close()
