"""Reacher environments; importing this package registers ``lfo/MultiReacher-v0`` with gymnasium."""

import gymnasium as gym

from lfo.envs.reacher import MultiReacherEnv

ENV_ID = "lfo/MultiReacher-v0"

if ENV_ID not in gym.registry:
    # 500 steps: the longest demonstration the original rejection rule keeps.
    gym.register(id=ENV_ID, entry_point="lfo.envs.reacher:MultiReacherEnv", max_episode_steps=500)

__all__ = ["ENV_ID", "MultiReacherEnv"]
