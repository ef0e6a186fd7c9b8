"""PPO env steps per second with the learned reward vs the ground-truth reward, in ONE run.

    .venv/bin/python bench/bench_ppo_reward.py [--steps 8192] [--n-envs 1 2] [--vec-env dummy|subproc]
        [--batching rollout step] [--reward-threads 0 2] [--embed-ahead [thread] [process] [process_renders]]
        [--reward-ckpt R.ckpt]
        [--json out.json]

For each ``--n-envs`` value: the same PPO (REFERENCE §4 settings, ``n_steps`` 2048 per env) on
subtask 0 of a two-target task, once with the env's reward and once per ``--batching`` mode of the
learned reward (every step rendered; g on all envs' frames once per step, or on a whole rollout's
frames at its end, on one thread or on each of ``--reward-threads``, or with ``--embed-ahead`` in a
worker thread or process while the rollout runs; ``process_renders``: that process renders the frames
too, ``ppo.worker_renders``), alternating, so all see the same machine load. The learned reward is the given reward checkpoint's subtask 0, or an untrained g
(the cost does not depend on the weights). Also times the parts of one step in isolation: env
step, render, g on a batch of ``n_envs`` frames. Target: learned/ground-truth >= 0.6.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from lfo.models.components.reward_net import LearnedReward, TimeOrderNet

TASK = {"task_colors": [0, 1], "subtask_colors": [0, 1], "n_joints": 2}


def learned_reward(ckpt: str | None) -> LearnedReward:
    if ckpt is None:
        torch.manual_seed(0)
        return LearnedReward(TimeOrderNet())
    from lfo.models.reward_module import RewardPairwiseModule

    return RewardPairwiseModule.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True).reward(0)


def time_parts(reward: LearnedReward, n_envs: int, chunk: int, repeats: int = 300) -> dict[str, float]:
    """Milliseconds per call of each part of a learned-reward step, measured alone, and of g per
    frame on a chunk of ``chunk`` frames (what a rollout's reward costs per step, batched)."""
    from lfo.rl.ppo import subtask_env_factory

    env = subtask_env_factory(TASK, 0)()
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(repeats, 2)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    step_ms = (time.perf_counter() - start) / repeats * 1e3
    start = time.perf_counter()
    for _ in range(repeats):
        frame = env.render()
    render_ms = (time.perf_counter() - start) / repeats * 1e3
    env.close()
    frames = np.repeat(frame[None], n_envs, axis=0)
    anchors = reward.embed_frames(frames)
    start = time.perf_counter()
    for _ in range(repeats):
        reward.step_rewards(anchors, anchors, reward.embed_frames(frames))
    g_ms = (time.perf_counter() - start) / repeats * 1e3
    chunks = np.repeat(frame[None], chunk, axis=0)
    reward.embed_frames(chunks)
    start = time.perf_counter()
    for _ in range(max(1, repeats // 100)):
        reward.embed_frames(chunks)
    g_chunk_ms = (time.perf_counter() - start) / max(1, repeats // 100) / chunk * 1e3
    return {"env_step_ms": step_ms, "render_ms": render_ms, f"g_batch{n_envs}_ms": g_ms,
            f"g_per_frame_in_chunks_of_{chunk}_ms": g_chunk_ms}


WORKERS = {"thread": {"embed_worker": "thread"}, "process": {"embed_worker": "process"},
           "process_renders": {"embed_worker": "process", "worker_renders": True}}  # --embed-ahead kinds


def variant_name(batching: str, reward_threads: int, embed_worker: str | None) -> str:
    """``embed_worker``: a ``WORKERS`` kind with ppo.embed_ahead on, None for off."""
    name = batching + (f"_threads{reward_threads}" if reward_threads else "")
    if embed_worker is None:
        return name
    return name + "_ahead" + ("" if embed_worker == "thread" else f"_{embed_worker}")


def main() -> None:
    # here, not at the top: a worker process re-imports this module, and should not load SB3 and pybullet
    from lfo.rl.ppo import PPOSettings, subtask_env_factory, train_ppo

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8192, help="PPO env steps per measurement")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=2, help="alternating measurements per condition")
    parser.add_argument("--vec-env", default="dummy", choices=["dummy", "subproc"],
                        help="vector env of the learned-reward condition (ground truth: always dummy, its fastest)")
    parser.add_argument("--batching", nargs="+", default=["rollout", "step"], choices=["rollout", "step"],
                        help="ppo.reward_batching modes of the learned reward to time")
    parser.add_argument("--reward-threads", type=int, nargs="+", default=[0],
                        help="ppo.reward_threads of the rollout-batched learned reward (0: one thread, as PPO)")
    parser.add_argument("--embed-ahead", nargs="*", default=None, choices=list(WORKERS),
                        help="also time the rollout-batched reward with ppo.embed_ahead, g in a worker of each "
                             "kind given (ppo.embed_worker; process_renders: a process with ppo.worker_renders; "
                             "no kind: thread)")
    parser.add_argument("--embed-chunk", type=int, default=PPOSettings.embed_chunk,
                        help="ppo.embed_chunk: frames per call of g when embedding ahead")
    parser.add_argument("--reward-ckpt", default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    reward = learned_reward(args.reward_ckpt)
    results = {"machine": platform.processor() or platform.machine(), "torch_threads": 1, "steps": args.steps,
               "embed_chunk": args.embed_chunk, "rows": []}
    torch.set_num_threads(1)
    for n_envs in args.n_envs:
        gt_settings = PPOSettings(total_timesteps=args.steps, n_envs=n_envs, n_steps=2048, eval_episodes=0, seed=0)
        variants = [(mode, threads, None) for mode in args.batching
                    for threads in (args.reward_threads if mode == "rollout" else [0])]
        if args.embed_ahead is not None and "rollout" in args.batching:
            variants += [("rollout", 0, worker) for worker in (args.embed_ahead or ["thread"])]
        conditions = [("ground_truth", None, gt_settings)] + [
            (f"learned_{variant_name(*variant)}", reward,
             PPOSettings(**{**vars(gt_settings), "vec_env": args.vec_env, "reward_batching": variant[0],
                            "reward_threads": variant[1], "embed_ahead": variant[2] is not None,
                            **WORKERS.get(variant[2], {}), "embed_chunk": args.embed_chunk}))
            for variant in variants
        ]
        speeds = {name: [] for name, _, _ in conditions}
        for _ in range(args.repeats):
            for name, condition, settings in conditions:
                run = train_ppo(settings, subtask_env_factory(TASK, 0), condition, output_dir=None, evaluate=False)
                speeds[name].append(run.steps_per_s)
        row = {"n_envs": n_envs, "learned_vec_env": args.vec_env,
               **{f"{name}_steps_per_s": float(np.median(v)) for name, v in speeds.items()},
               **time_parts(reward, n_envs, args.embed_chunk)}
        modes = [variant_name(*variant) for variant in variants]
        for mode in modes:
            row[f"ratio_{mode}"] = row[f"learned_{mode}_steps_per_s"] / row["ground_truth_steps_per_s"]
        results["rows"].append(row)
        print(json.dumps(row), flush=True)
    print("| n_envs | ground truth steps/s | " + " | ".join(f"learned ({m}) steps/s | ratio ({m})" for m in modes)
          + f" | env step ms | render ms | g ms (per step call) | g ms per frame (chunks of {args.embed_chunk}) |")
    print("|---|---|" + "---|---|" * len(modes) + "---|---|---|---|")
    for row in results["rows"]:
        g_key = next(k for k in row if k.startswith("g_batch"))
        cells = " | ".join(f"{row[f'learned_{m}_steps_per_s']:.0f} | {row[f'ratio_{m}']:.2f}" for m in modes)
        print(f"| {row['n_envs']} | {row['ground_truth_steps_per_s']:.0f} | {cells} | "
              f"{row['env_step_ms']:.3f} | {row['render_ms']:.3f} | {row[g_key]:.3f} | "
              f"{row[f'g_per_frame_in_chunks_of_{args.embed_chunk}_ms']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
