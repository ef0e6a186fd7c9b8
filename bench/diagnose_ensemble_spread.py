"""Would a pessimistic ensemble (mean minus k times the members' spread) find the goal better?

For each subtask of a reward checkpoint trained with ``model.ensemble`` > 1: random arm poses of
random scenes of the task's PPO env (``bench/diagnose_reward.py``'s ``random_states`` probe), each
member's potential (cumulative reward from the scene's first frame), then for each k the potential
``mean - k * std`` over the members: the share of scenes whose highest potential lies within the
completion radius of the target, and the Spearman correlation with -distance. k = 0 is the reward
PPO trains on. The env's state is used only to measure.

    .venv/bin/python bench/diagnose_ensemble_spread.py --ckpt RUN/checkpoints/best.ckpt [--k 0 0.5 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from lfo import runs
from lfo.models.components.reward_net import LearnedReward
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.ppo import make_task_env, subtask_target

# the random-pose scenes of bench/diagnose_reward.py's random_states probe (bench/ is on sys.path
# when a script in it runs)
from diagnose_reward import random_pose_scene  # noqa: E402


def member_potentials(members: list[LearnedReward], frames: list[np.ndarray]) -> np.ndarray:
    """``(members, poses)``: each member's potential of every frame after the first."""
    batch = np.stack(frames)[None]
    return np.stack([member.cumulative_reward(batch)[0].cpu().numpy()[1:] for member in members])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="a model=reward_pairwise checkpoint with model.ensemble > 1")
    parser.add_argument("--k", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--poses", type=int, default=64)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)

    module = runs.load_module(args.ckpt, expected=RewardPairwiseModule)
    results = {"ckpt": args.ckpt, "subtasks": {}}
    for k, net in enumerate(module.nets):
        if len(net.members) < 2:
            raise SystemExit(f"{args.ckpt}: subtask {k}'s g is a single network; train it with model.ensemble > 1")
        members = [LearnedReward(member) for member in net.members]
        env = make_task_env(module.task_info, (subtask_target(module.task_info, k),))
        radius = env.completion_radius
        rng = np.random.default_rng(k)
        near, correlation = {s: [] for s in args.k}, {s: [] for s in args.k}
        try:
            for scene in range(args.scenes):
                frames, distances = random_pose_scene(env, scene, rng, args.poses)
                values = member_potentials(members, frames)
                for spread in args.k:
                    pessimistic = values.mean(0) - spread * values.std(0)
                    near[spread].append(distances[int(np.argmax(pessimistic))] < radius)
                    correlation[spread].append(spearmanr(pessimistic, -np.asarray(distances)).correlation)
        finally:
            env.close()
        results["subtasks"][k] = {str(s): {"argmax_within_radius": float(np.mean(near[s])),
                                           "spearman_neg_distance": float(np.nanmean(correlation[s]))} for s in args.k}
        print(json.dumps({"subtask": k, **results["subtasks"][k]}), flush=True)
    if args.json:
        runs.atomic_write_text(Path(args.json), json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
