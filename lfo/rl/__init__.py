"""RL on learned rewards (REFERENCE §4): the learned-reward wrappers, PPO per subtask, chained execution.

- :mod:`lfo.rl.wrappers`: render every step, R_t = g(o_0, o_{t+1}) - g(o_0, o_t) batched over vector
  envs, the env's own reward kept in ``info["true_reward"]``;
- :mod:`lfo.rl.ppo`: :class:`PPOSettings` (the original's hyper-parameters as defaults),
  :func:`train_ppo`, :func:`evaluate_success`, behavioural-cloning warm start;
- :mod:`lfo.rl.chain`: the subtask policies in the demo's order on the whole task;
- :mod:`lfo.rl.rollouts`: filmed episodes of a policy (mp4, filmstrip PNG, GIF for wandb).
"""

from lfo.rl.chain import SubtaskPolicy, run_chained
from lfo.rl.rollouts import Rollout, record_chained, record_episodes, write_rollouts
from lfo.rl.ppo import PPORun, PPOSettings, evaluate_success, subtask_env_factory, train_ppo
from lfo.rl.wrappers import LearnedRewardVecEnv, LearnedRewardWrapper, RenderFrame

__all__ = [
    "LearnedRewardVecEnv", "LearnedRewardWrapper", "PPORun", "PPOSettings", "RenderFrame", "Rollout", "SubtaskPolicy",
    "evaluate_success", "record_chained", "record_episodes", "run_chained", "subtask_env_factory", "train_ppo",
    "write_rollouts",
]
