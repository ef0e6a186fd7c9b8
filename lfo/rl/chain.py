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

from lfo.rl.ppo import make_task_env, normalize, subtask_target


@dataclass
class SubtaskPolicy:
    """Anything with SB3's ``predict(obs, deterministic)`` and the observation statistics it was trained with."""

    model: object
    obs_rms: RunningMeanStd | None = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(normalize(obs[None], self.obs_rms), deterministic=True)
        return action[0]


def run_chained(policies: Sequence[SubtaskPolicy], task: dict, n_trials: int, seed: int,
                max_steps_per_subtask: int = 150, record: bool = False) -> dict:
    """Whole-task success rate of ``policies`` (one per subtask, in the demo's order).

    Returns ``success_rate``, ``subtask_reached`` (fraction of trials completing subtask k, for each
    k) and, with ``record``, ``trials``: per trial the list of policy indices used at each step."""
    n_subtasks = len(task["subtask_colors"])
    if len(policies) != n_subtasks:
        raise ValueError(f"run_chained: {len(policies)} policies for a task of {n_subtasks} subtasks")
    goal_sequence = [subtask_target(task, k) for k in range(n_subtasks)]
    env = make_task_env(task, goal_sequence, render=False)
    successes, reached, trials = [], np.zeros(n_subtasks), []
    try:
        for trial in range(n_trials):
            obs, info = env.reset(seed=seed + trial)
            used, steps_on_subtask, success = [], 0, False
            while steps_on_subtask < max_steps_per_subtask:
                subtask = info["subtask"]
                obs, _, terminated, _, info = env.step(policies[subtask].act(obs))
                used.append(subtask)
                steps_on_subtask += 1
                if info["subtask_completed"]:
                    reached[subtask] += 1
                    steps_on_subtask = 0
                if terminated:
                    success = bool(info["is_success"])
                    break
            successes.append(success)
            if record:
                trials.append(used)
    finally:
        env.close()
    result = {"success_rate": float(np.mean(successes)),
              "subtask_reached": (reached / max(n_trials, 1)).tolist(), "trials_run": n_trials}
    if record:
        result["trials"] = trials
    return result
