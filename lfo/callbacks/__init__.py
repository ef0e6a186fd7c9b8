"""Lightning callbacks: checkpointing, segmentation plots, PPO evaluation, rollout videos, weight averaging."""
