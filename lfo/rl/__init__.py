"""RL on learned rewards (REFERENCE §4): the learned-reward wrappers, PPO per subtask, chained execution.

- :mod:`lfo.rl.wrappers`: render every step, R_t = g(o_0, o_{t+1}) - g(o_0, o_t) batched over vector
  envs, the env's own reward kept in ``info["true_reward"]``;
- :mod:`lfo.rl.ppo`: :class:`PPOSettings` (the original's hyper-parameters as defaults),
  :func:`train_ppo`, :func:`evaluate_success`, behavioural-cloning warm start;
- :mod:`lfo.rl.chain`: the subtask policies in the demo's order on the whole task;
- :mod:`lfo.rl.rollouts`: filmed episodes of a policy (mp4, filmstrip PNG, GIF for wandb);
- :mod:`lfo.rl.embedding_process`: what an embedding worker process runs.

The names below load on first use: importing the package alone (as an embedding worker process
does, for :mod:`lfo.rl.embedding_process`) loads neither stable-baselines3 nor pybullet.
"""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for type checkers and editors; at run time the names load in __getattr__
    from lfo.rl.chain import SubtaskPolicy, run_chained
    from lfo.rl.ppo import PPORun, PPOSettings, evaluate_success, subtask_env_factory, train_ppo
    from lfo.rl.rollouts import Rollout, record_chained, record_episodes, write_rollouts
    from lfo.rl.wrappers import LearnedRewardVecEnv, LearnedRewardWrapper, RenderFrame

_EXPORTS = {
    "LearnedRewardVecEnv": "lfo.rl.wrappers", "LearnedRewardWrapper": "lfo.rl.wrappers", "RenderFrame": "lfo.rl.wrappers",
    "PPORun": "lfo.rl.ppo", "PPOSettings": "lfo.rl.ppo", "evaluate_success": "lfo.rl.ppo",
    "subtask_env_factory": "lfo.rl.ppo", "train_ppo": "lfo.rl.ppo",
    "SubtaskPolicy": "lfo.rl.chain", "run_chained": "lfo.rl.chain",
    "Rollout": "lfo.rl.rollouts", "record_chained": "lfo.rl.rollouts", "record_episodes": "lfo.rl.rollouts",
    "write_rollouts": "lfo.rl.rollouts",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'lfo.rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # the next look-up is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
