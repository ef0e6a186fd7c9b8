"""Multi-step execution: the subtask policies in the demo's order on the whole task.

One :class:`~lfo.envs.reacher.MultiReacherEnv` with ``goal_sequence`` = the demo's order of the
task's targets; its observation always describes the *current* goal, and ``info["subtask"]``
says which one that is. At every step the policy of the current subtask acts; when the env
reports ``subtask_completed`` the next step is taken by the next subtask's policy. Each subtask
gets ``max_steps_per_subtask`` steps (the per-subtask RL episode length); a trial succeeds when
the env reports ``is_success`` (all subtasks complete).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.running_mean_std import RunningMeanStd

from lfo.envs.reacher import MultiReacherEnv
from lfo.rl.ppo import CHAINED_SEED_OFFSET, make_task_env, normalize, subtask_target


@dataclass
class SubtaskPolicy:
    """Anything with SB3's ``predict(obs, deterministic)`` and the observation statistics it was trained with."""

    model: object
    obs_rms: RunningMeanStd | None = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(normalize(obs[None], self.obs_rms), deterministic=True)
        return action[0]


def whole_task_trials(policies: Sequence[SubtaskPolicy], task: dict, n_trials: int, ppo_seed: int,
                      max_steps_per_subtask: int = 150) -> dict:
    """The chained whole-task measurement that ends a run of PPO seed ``ppo_seed``
    (:class:`lfo.callbacks.PPOEvaluation`): :func:`run_chained` on the trials of
    ``ppo_seed + CHAINED_SEED_OFFSET``; the same for policies loaded back."""
    return run_chained(policies, task, n_trials, ppo_seed + CHAINED_SEED_OFFSET, max_steps_per_subtask)


def run_chained(policies: Sequence[SubtaskPolicy], task: dict, n_trials: int, seed: int,
                max_steps_per_subtask: int = 150, record: bool = False) -> dict:
    """Whole-task success rate of ``policies`` (one per subtask, in the demo's order).

    Returns ``success_rate``, ``subtask_reached`` (fraction of trials completing subtask k, for each
    k) and, with ``record``, ``trials``: per trial the list of policy indices used at each step."""
    env = chained_env(policies, task, render=False)
    successes, reached, trials = [], np.zeros(len(policies)), []
    try:
        for trial in range(n_trials):
            result = chained_trial(env, policies, seed + trial, max_steps_per_subtask)
            successes.append(result["success"])
            reached[: result["subtasks_completed"]] += 1
            if record:
                trials.append(result["policies_used"])
    finally:
        env.close()
    result = {"success_rate": float(np.mean(successes)),
              "subtask_reached": (reached / max(n_trials, 1)).tolist(), "trials_run": n_trials}
    if record:
        result["trials"] = trials
    return result


def chained_env(policies: Sequence[SubtaskPolicy], task: dict, render: bool) -> MultiReacherEnv:
    """The whole task's env, its goals in the demo's order; one policy per subtask is checked here."""
    n_subtasks = len(task["subtask_colors"])
    if len(policies) != n_subtasks:
        raise ValueError(f"run_chained: {len(policies)} policies for a task of {n_subtasks} subtasks")
    return make_task_env(task, [subtask_target(task, k) for k in range(n_subtasks)], render=render)


def chained_trial(env: MultiReacherEnv, policies: Sequence[SubtaskPolicy], seed: int, max_steps_per_subtask: int,
                  frames: list[np.ndarray] | None = None) -> dict:
    """One trial: ``success``, ``subtasks_completed`` (subtasks complete in order, from the first)
    and ``policies_used`` (the policy index of each step). With ``frames`` (a list; the env renders)
    the frame after reset and after every step is appended."""
    obs, info = env.reset(seed=seed)
    if frames is not None:
        frames.append(env.render())
    used, steps_on_subtask, completed, success = [], 0, 0, False
    while steps_on_subtask < max_steps_per_subtask:
        subtask = info["subtask"]
        obs, _, terminated, _, info = env.step(policies[subtask].act(obs))
        if frames is not None:
            frames.append(env.render())
        used.append(subtask)
        steps_on_subtask += 1
        if info["subtask_completed"]:
            completed += 1
            steps_on_subtask = 0
        if terminated:
            success = bool(info["is_success"])
            break
    return {"success": success, "subtasks_completed": completed, "policies_used": used}
