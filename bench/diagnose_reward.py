"""How a learned reward's potential relates to the true one, at the scales PPO works on.

For each subtask of a reward checkpoint, in the task's PPO env (privileged state used to
*measure* only; nothing here feeds back into training or checkpoint choice):

- ``expert``: along the scripted expert's executions from random starts, Spearman of the
  cumulative learned reward with time and with -distance to the target (what held-out demo
  segments measure, but in the RL env);
- ``random_states``: over random arm poses of one scene, Spearman of the potential with
  -distance, and the distance at the pose of highest potential (a spurious maximum is far away);
- ``local``: along short continuous joint sweeps (60 poses over 1 rad, about a policy step
  apart), the correlation of the per-step learned reward with the per-step decrease of distance
  and the share of steps where their signs agree: what PPO's advantages see.
- ``goal_neighbourhood``: on a polar grid of fingertip positions around the target (radii up to
  12 cm, 12 directions, poses by inverse kinematics), where the potential peaks: its distance to
  the target, and the cosine between the peak's offset and the direction to the task's other
  target (for subtask 1, where its clips come from: near +1 says the potential peaks on the way
  in, short of the target).

    .venv/bin/python bench/diagnose_reward.py --ckpt RUN/checkpoints/last.ckpt [--episodes 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.stats import spearmanr

from lfo.envs.experts import ReachingExpert
from lfo.envs.reacher import InverseKinematics
from lfo.models.components.reward_net import LearnedReward
from lfo.models.reward_module import RewardPairwiseModule
from lfo.rl.ppo import make_task_env, subtask_target


def potential(reward, frames: list[np.ndarray]) -> np.ndarray:
    return reward.cumulative_reward(np.stack(frames)[None])[0].cpu().numpy()


def expert_paths(reward, env, episodes: int) -> dict:
    with_time, with_distance = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=100 + episode, options={"min_start_distance": 0.1})
        expert, frames, distances = ReachingExpert(), [env.render()], [env.goal_distance]
        for _ in range(150):
            obs, _, terminated, _, _ = env.step(expert(obs))
            frames.append(env.render())
            distances.append(env.goal_distance)
            if terminated:
                break
        values = potential(reward, frames)
        with_time.append(spearmanr(values, np.arange(len(values))).correlation)
        with_distance.append(spearmanr(values, -np.asarray(distances)).correlation)
    return {"spearman_time": float(np.nanmean(with_time)), "spearman_neg_distance": float(np.nanmean(with_distance))}


def random_pose_scene(env, scene: int, rng: np.random.Generator, poses: int = 64) -> tuple[list, list]:
    """Scene ``scene`` (reset seed 200 + scene) and ``poses`` random arm poses in it: the frames
    (the reset frame first) and each pose's fingertip distance to the target."""
    env.reset(seed=200 + scene)
    frames, distances = [env.render()], []
    for _ in range(poses):
        env.set_arm_pose([rng.uniform(-np.pi, np.pi), rng.uniform(-3.0, 3.0)])
        frames.append(env.render())
        distances.append(env.goal_distance)
    return frames, distances


def random_states(reward, env, episodes: int, rng: np.random.Generator, poses: int = 64) -> dict:
    correlations, argmax_distance = [], []
    for episode in range(episodes):
        frames, distances = random_pose_scene(env, episode, rng, poses)
        values = potential(reward, frames)[1:]
        correlations.append(spearmanr(values, -np.asarray(distances)).correlation)
        argmax_distance.append(distances[int(np.argmax(values))])
    argmax_distance = np.asarray(argmax_distance)
    return {"spearman_neg_distance": float(np.nanmean(correlations)),
            "argmax_distance_median": float(np.median(argmax_distance)),
            "argmax_within_0.05": float(np.mean(argmax_distance < 0.05))}


def local_sweeps(reward, env, episodes: int, rng: np.random.Generator) -> dict:
    correlations, agreements = [], []
    for episode in range(episodes):
        env.reset(seed=300 + episode)
        start = rng.uniform(-np.pi, np.pi, 2)
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        frames, distances = [], []
        for s in np.linspace(0.0, 1.0, 60):
            env.set_arm_pose(start + s * direction)
            frames.append(env.render())
            distances.append(env.goal_distance)
        learned, progress = np.diff(potential(reward, frames)), -np.diff(distances)
        moving = np.abs(progress) > 1e-4
        correlations.append(np.corrcoef(learned, progress)[0, 1])
        agreements.append(np.mean(np.sign(learned[moving]) == np.sign(progress[moving])))
    return {"corr_step_reward_progress": float(np.nanmean(correlations)), "sign_agreement": float(np.mean(agreements))}


def goal_neighbourhood(reward, env, episodes: int, rng: np.random.Generator,
                       radii=(0.0, 0.02, 0.04, 0.06, 0.09, 0.12), directions: int = 12) -> dict:
    solver = InverseKinematics(env.n_joints)
    peak_distance, peak_cosine = [], []
    for episode in range(episodes):
        env.reset(seed=400 + episode)
        target = env.target_positions[env.current_target]
        others = [q for i, q in enumerate(env.target_positions) if i != env.current_target]
        frames, offsets = [env.render()], []
        for radius in radii:
            for angle in np.linspace(0.0, 2 * np.pi, directions, endpoint=False) if radius else [0.0]:
                point = target + radius * np.array([np.cos(angle), np.sin(angle)])
                env.set_arm_pose(solver.solve(point, rng.uniform(-np.pi, np.pi, env.n_joints)))
                if np.linalg.norm(env.fingertip - point) > 0.005:  # out of reach
                    continue
                frames.append(env.render())
                offsets.append(point - target)
        values = potential(reward, frames)[1:]
        offset = offsets[int(np.argmax(values))]
        peak_distance.append(float(np.linalg.norm(offset)))
        if others and np.linalg.norm(offset) > 0:
            toward = others[0] - target
            peak_cosine.append(float(offset @ toward / (np.linalg.norm(offset) * np.linalg.norm(toward))))
    return {"peak_distance_median": float(np.median(peak_distance)),
            "peak_within_0.05": float(np.mean(np.asarray(peak_distance) < 0.05)),
            "peak_cosine_to_other_target_mean": float(np.mean(peak_cosine)) if peak_cosine else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="a model=reward_pairwise checkpoint")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    module = RewardPairwiseModule.load_from_checkpoint(args.ckpt, map_location="cpu", weights_only=False)
    task = module.task_info
    if not task:
        raise SystemExit(f"{args.ckpt}: no task in the checkpoint (train it through the reward DataModule)")
    results = {"ckpt": args.ckpt, "subtasks": {}}
    for k in range(len(module.nets)):
        # the progress form whatever model.reward_form says: its cumulative sum is g's potential
        reward = LearnedReward(module.reward(k).net, scale=module.hparams.reward_scale)
        env = make_task_env(task, (subtask_target(task, k),))
        rng = np.random.default_rng(k)
        try:
            results["subtasks"][k] = {"expert": expert_paths(reward, env, args.episodes),
                                      "random_states": random_states(reward, env, args.episodes, rng),
                                      "local": local_sweeps(reward, env, args.episodes, rng),
                                      "goal_neighbourhood": goal_neighbourhood(reward, env, args.episodes, rng)}
        finally:
            env.close()
        print(json.dumps({"subtask": k, **results["subtasks"][k]}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
