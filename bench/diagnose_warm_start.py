"""How far does the behavioural-cloning warm start get on its own, before any PPO step?

For each subtask of a reward checkpoint's task (its stored ``task_info``: the demo's states,
actions and labels), each subtask start and each PPO seed, this builds the policy exactly as
``train_ppo`` does with ``bc_epochs`` (observation statistics started from the demo, the mean action
regressed onto the demo's actions), trains 0 PPO steps, and evaluates it deterministically with the
env's completion rule. Measures whether PPO starts from a policy that already reaches the goal.

    .venv/bin/python bench/diagnose_warm_start.py --ckpt REWARD_CKPT --episodes 100 --seeds 0 1 2 3 --json OUT.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from lfo import runs
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.ppo import SUBTASK_STARTS, PPOSettings, demo_subtask_pairs, subtask_env_factory, train_ppo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="a reward-model checkpoint (model=reward_pairwise)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--bc-epochs", type=int, default=200)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()

    # the reward module restores its task (demo states, actions, labels) from the checkpoint
    task = runs.load_module(args.ckpt, expected=RewardPairwiseModule).task_info
    results = {}
    for subtask in range(len(task["subtask_colors"])):
        bc_pairs = demo_subtask_pairs(task, subtask)
        for start in SUBTASK_STARTS if subtask > 0 else SUBTASK_STARTS[:1]:
            make_env = subtask_env_factory(task, subtask, render=False, start=start)
            rates = []
            for seed in args.seeds:
                settings = PPOSettings(total_timesteps=0, bc_epochs=args.bc_epochs, eval_episodes=args.episodes,
                                       progress_bar=False, seed=seed, subtask_start=start)
                rates.append(train_ppo(settings, make_env, bc_pairs=bc_pairs).evaluation["success_rate"])
            key = f"subtask_{subtask}/{start}"
            results[key] = {"success_rate_per_seed": rates, "mean": float(np.mean(rates)), "demo_pairs": len(bc_pairs[0])}
            print(f"{key}: success {' '.join(f'{r:.2f}' for r in rates)} (PPO seeds {args.seeds}), "
                  f"{len(bc_pairs[0])} demo pairs", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"ckpt": args.ckpt, "episodes": args.episodes, "seeds": args.seeds, **results}, f, indent=2)


if __name__ == "__main__":
    main()
