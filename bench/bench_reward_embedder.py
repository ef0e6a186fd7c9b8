"""Time of g's frame embedding per call: the training network (eval mode) against the folded
inference embedder that :class:`lfo.models.components.reward_net.LearnedReward` uses, in ONE run.

    .venv/bin/python bench/bench_reward_embedder.py [--embedder paper|keypoints] [--batch 1 2 8 1024]
        [--calls 2000] [--json out.json]

Both embed the same uint8 frames (converted the same way), one torch thread, alternating blocks so
both see the same machine load; reports the median of the blocks in microseconds per call and per
frame. A batch of 1 024 is what the rollout-batched reward embeds per call; a block makes at
least 2 calls and about ``--calls`` frames' worth of work otherwise.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from lfo.models.components.reward_net import LearnedReward, TimeOrderNet, frames_to_input


def per_call_us(fn, frames, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn(frames)
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--embedder", default="paper", choices=["paper", "keypoints"])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 2, 8])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--blocks", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = TimeOrderNet(embedder=args.embedder).eval()
    reward = LearnedReward(net)

    @torch.no_grad()
    def network(frames):
        return net.embed(frames_to_input(frames, "cpu"))

    rows = []
    for batch in args.batch:
        frames = np.random.default_rng(0).integers(0, 256, size=(batch, 64, 64, 3), dtype=np.uint8)
        calls = max(2, args.calls // args.blocks // batch)
        times = {"network_us": [], "folded_us": []}
        for _ in range(args.blocks):
            times["network_us"].append(per_call_us(network, frames, calls))
            times["folded_us"].append(per_call_us(reward.embed_frames, frames, calls))
        row = {"embedder": args.embedder, "batch": batch, **{k: float(np.median(v)) for k, v in times.items()}}
        row["folded_us_per_frame"] = row["folded_us"] / batch
        row["speedup"] = row["network_us"] / row["folded_us"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.machine(), "torch_threads": 1, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
