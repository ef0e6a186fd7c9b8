"""How subtask policies fail, and whether their learned reward agreed with where they went.

For each policy folder (``ppo/<tag>/ppo_subtask_<k>``, as ``train_ppo`` saves it), deterministic
episodes in the subtask's PPO env, with the env's true state used to *measure* only. Each failed
episode falls in one class, by the fingertip's distance to the subtask's target:

- ``never_near``: never inside the completion radius;
- ``reached_and_left``: inside it at some step, and at least twice the radius away at the end;
- ``lingered_near``: the rest (it came within reach and stayed near, short of the completion rule).

Along each episode the learned potential (the cumulative learned reward from the first frame, what
PPO's return adds up) is read at the closest approach and at the end. ``reward_prefers_the_end`` is
the share of failed episodes where it is higher at the end: there the reward itself led the policy
away (a spurious maximum); where it is lower, the reward said the goal was better and PPO did not
learn to stay. ``joint0_turns_median`` (all episodes) is how many full turns the base joint makes
per episode: it is unlimited and the arm undamped, so a policy can spin it through the goal.

    .venv/bin/python bench/diagnose_policy_failures.py --ckpt RUN/checkpoints/best.ckpt \\
        --policies RUN/ppo/final/ppo_subtask_0 RUN/ppo/final/ppo_subtask_1 [--episodes 40] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import torch

from lfo import runs
from lfo.envs.experts import joints_from_observation
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.ppo import SUBTASK_STARTS, load_policy, normalize, subtask_env_factory

FAILURE_CLASSES = ("never_near", "reached_and_left", "lingered_near")


def subtask_of(folder: str) -> int:
    match = re.search(r"subtask_(\d+)$", str(folder).rstrip("/"))
    if match is None:
        raise SystemExit(f"{folder}: expected a policy folder named ppo_subtask_<k> (as train_ppo saves it)")
    return int(match.group(1))


def base_angle(obs: np.ndarray) -> float:
    return float(joints_from_observation(obs, 1)[1][0])


def run_episode(model, obs_rms, env, seed: int) -> tuple[bool, np.ndarray, np.ndarray, float]:
    """One deterministic episode: success, the fingertip's distance to the target, the frames and
    the base joint's full turns."""
    obs, info = env.reset(seed=seed)
    frames, distances, angles, done = [env.render()], [info["distance"]], [base_angle(obs)], False
    while not done:
        action, _ = model.predict(normalize(obs[None], obs_rms), deterministic=True)
        obs, _, terminated, truncated, info = env.step(action[0])
        frames.append(env.render())
        distances.append(info["distance"])
        angles.append(base_angle(obs))
        done = terminated or truncated
    turns = float(np.sum(np.abs(np.diff(np.unwrap(angles)))) / (2 * np.pi))
    return bool(info["is_success"]), np.asarray(distances), np.stack(frames), turns


def failure_class(distances: np.ndarray, radius: float) -> str:
    if distances.min() >= radius:
        return "never_near"
    return "reached_and_left" if distances[-1] >= 2 * radius else "lingered_near"


def diagnose(model, obs_rms, env, reward, episodes: int, seed: int, radius: float) -> dict:
    failures, turns = [], []
    for episode in range(episodes):
        success, distances, frames, episode_turns = run_episode(model, obs_rms, env, seed + episode)
        turns.append(episode_turns)
        if success:
            continue
        potential = reward.cumulative_reward(frames[None])[0].cpu().numpy()
        closest = int(distances.argmin())
        failures.append({"class": failure_class(distances, radius), "closest": float(distances[closest]),
                         "end": float(distances[-1]), "potential_closest": float(potential[closest]),
                         "potential_end": float(potential[-1])})
    summary = {"episodes": episodes, "success_rate": 1.0 - len(failures) / episodes, "failures": len(failures),
               "joint0_turns_median": float(np.median(turns))}
    if failures:
        summary.update({name: sum(f["class"] == name for f in failures) / len(failures) for name in FAILURE_CLASSES})
        summary["closest_median"] = float(np.median([f["closest"] for f in failures]))
        summary["end_median"] = float(np.median([f["end"] for f in failures]))
        summary["reward_prefers_the_end"] = float(np.mean([f["potential_end"] > f["potential_closest"] for f in failures]))
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="the reward checkpoint the policies trained on (model=reward_pairwise)")
    parser.add_argument("--policies", nargs="+", required=True, help="policy folders named ppo_subtask_<k>")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1000, help="the first episode's reset seed")
    parser.add_argument("--max-episode-steps", type=int, default=150)
    parser.add_argument("--subtask-start", choices=SUBTASK_STARTS, default="previous_target")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)

    module = runs.load_module(args.ckpt, expected=RewardPairwiseModule)
    results = {"ckpt": args.ckpt, "episodes": args.episodes, "seed": args.seed, "policies": {}}
    for folder in args.policies:
        subtask = subtask_of(folder)
        model, obs_rms = load_policy(folder)
        env = subtask_env_factory(module.task_info, subtask, args.max_episode_steps, start=args.subtask_start)()
        try:
            radius = env.unwrapped.completion_radius
            summary = diagnose(model, obs_rms, env, module.reward(subtask), args.episodes, args.seed, radius)
        finally:
            env.close()
        results["policies"][str(Path(folder))] = {"subtask": subtask, **summary}
        print(json.dumps({"policy": folder, "subtask": subtask, **summary}), flush=True)
    if args.json:
        runs.atomic_write_text(Path(args.json), json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
