"""Evaluate saved subtask policies, and chain them on the whole task, as PPOEvaluation does.

``PPOEvaluation`` ends a run with 300 evaluation episodes per subtask policy and the chained
whole task. This repeats that end from the policies a run saved (``policy.zip`` and
``obs_rms.pkl`` in each ``ppo/<tag>/ppo_subtask_<k>/``) with the same functions and seeds
(``lfo.rl.ppo.final_evaluation``, ``lfo.rl.chain.whole_task_trials``). The policies may come from
different runs of the same task, e.g. subtask 0 from one run and subtask 1 from a run that
trained only subtask 1. The task (the demo's states and labels) is read from a reward checkpoint.

    .venv/bin/python bench/evaluate_policies.py --ckpt REWARD_CKPT --policies RUN/ppo/final/ppo_subtask_0 \
        OTHER_RUN/ppo/final/ppo_subtask_1 --seed 0 --json OUT.json
"""

from __future__ import annotations

import argparse
import json

import torch

from lfo import runs
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.chain import SubtaskPolicy, whole_task_trials
from lfo.rl.ppo import SUBTASK_STARTS, final_evaluation, load_policy, subtask_env_factory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="a reward-model checkpoint of the task (model=reward_pairwise)")
    parser.add_argument("--policies", nargs="+", required=True, help="one policy folder per subtask, in the demo's order")
    parser.add_argument("--seed", type=int, default=0, help="the run's PPO seed (callbacks.ppo_evaluation.ppo.seed)")
    parser.add_argument("--episodes", type=int, default=300, help="evaluation episodes per subtask")
    parser.add_argument("--chain-trials", type=int, default=300, help="whole-task trials (0: none)")
    parser.add_argument("--max-episode-steps", type=int, default=150)
    parser.add_argument("--subtask-start", choices=SUBTASK_STARTS, default="previous_target")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)

    task = runs.load_module(args.ckpt, expected=RewardPairwiseModule).task_info
    n_subtasks = len(task["subtask_colors"])
    if len(args.policies) != n_subtasks:
        parser.error(f"--policies: the task has {n_subtasks} subtasks, got {len(args.policies)} policy folders")
    results, policies = {"ckpt": args.ckpt, "policies": args.policies, "seed": args.seed}, []
    for subtask, folder in enumerate(args.policies):
        model, obs_rms = load_policy(folder)
        make_env = subtask_env_factory(task, subtask, args.max_episode_steps, start=args.subtask_start)
        results[f"subtask_{subtask}"] = final_evaluation(model, make_env, obs_rms, args.episodes, args.seed)
        print(f"subtask {subtask}: success {results[f'subtask_{subtask}']['success_rate']:.3f}", flush=True)
        policies.append(SubtaskPolicy(model, obs_rms))
    if args.chain_trials:
        results["whole_task"] = whole_task_trials(policies, task, args.chain_trials, args.seed,
                                                  max_steps_per_subtask=args.max_episode_steps)
        print(f"whole task: success {results['whole_task']['success_rate']:.3f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
