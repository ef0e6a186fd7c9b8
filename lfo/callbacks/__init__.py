"""Lightning callbacks: segmentation plots, PPO evaluation, rollout videos, weight averaging."""
