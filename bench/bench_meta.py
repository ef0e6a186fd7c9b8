"""Speed of one meta-iteration of `MetaLocalizer` against plain batched passes of the same network.

    .venv/bin/python bench/bench_meta.py [--episodes 4] [--snippets 25] [--iters 5] [--device cpu]

For MAML second order, MAML first order and Reptile (meta-batch `--episodes`, `--snippets` demo and
target snippets each, the paper's 3D CNN), one meta-iteration = `training_step` + backward + Adam
step, exactly what the Trainer runs. FLOPs are counted by `torch.utils.flop_counter` (matmuls and
convolutions, double-backward included), so FLOP/s compare how well each loop uses the machine
with a plain forward and a forward+backward of the same network on all the episodes' snippets in
one batch. Prints a markdown table and writes it as JSON with `--json`.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from lfo.models.meta_localizer_module import MetaLocalizer

SETTINGS = {
    "maml, 2nd order": dict(algorithm="maml", first_order=False),
    "maml, 1st order": dict(algorithm="maml", first_order=True),
    "reptile": dict(algorithm="reptile"),
}


def _episode_batch(n_episodes, n_snippets, n_way, device, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shape = (n_episodes, n_snippets, 3, 16, 64, 64)
    labels = torch.arange(n_snippets).mul(n_way).div(n_snippets, rounding_mode="floor").repeat(n_episodes, 1)
    mask = torch.ones(n_episodes, n_snippets, dtype=torch.bool)
    batch = {
        "support_x": torch.rand(shape, generator=gen),
        "support_y": labels.clone(),
        "support_mask": mask.clone(),
        "query_x": torch.rand(shape, generator=gen),
        "query_y": labels.clone(),
        "query_mask": mask.clone(),
        "task_id": torch.zeros(n_episodes, dtype=torch.long),
        "repeat": torch.zeros(n_episodes, dtype=torch.long),
    }
    batch = {k: v.to(device) for k, v in batch.items()}
    batch["n_way"] = n_way
    return batch


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, iters, device):
    fn()  # warm-up (allocator, kernels)
    _sync(device)
    start = time.perf_counter()
    for _ in range(iters):
        fn()
    _sync(device)
    return (time.perf_counter() - start) / iters


def _flops(fn):
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--snippets", type=int, default=25)
    parser.add_argument("--inner-steps", type=int, default=3)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    batch = _episode_batch(args.episodes, args.snippets, 2, device)
    rows = []

    for name, setting in SETTINGS.items():
        module = MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, inner_steps=args.inner_steps, **setting).to(device)
        optimizer = module.configure_optimizers()

        def meta_iteration():
            optimizer.zero_grad(set_to_none=True)
            module.training_step(batch, 0).backward()
            optimizer.step()

        module.log = lambda *a, **k: None  # no Trainer attached: logging is a no-op here
        seconds = _time(meta_iteration, args.iters, device)
        flops = _flops(meta_iteration)
        rows.append({"what": f"meta-iteration, {name}", "s": seconds, "it_per_s": 1 / seconds, "flops": flops})

    net = module.net
    all_snippets = torch.cat([batch["support_x"].flatten(0, 1), batch["query_x"].flatten(0, 1)])

    def forward():
        with torch.no_grad():
            net(all_snippets)

    def forward_backward():
        net.zero_grad(set_to_none=True)
        net(all_snippets).logsumexp(-1).sum().backward()

    for name, fn in (("forward", forward), ("forward+backward", forward_backward)):
        seconds = _time(fn, args.iters, device)
        rows.append(
            {"what": f"plain {name}, {len(all_snippets)} snippets", "s": seconds, "it_per_s": 1 / seconds, "flops": _flops(fn)}
        )

    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}"
    if device.type == "cuda":
        machine = torch.cuda.get_device_name(device)
    print(f"\n{machine}; meta-batch {args.episodes}, {args.snippets}+{args.snippets} snippets, {args.inner_steps} inner steps\n")
    print("| what | s / iteration | iterations / s | GFLOP / iteration | GFLOP/s |")
    print("|---|---|---|---|---|")
    for row in rows:
        row["gflop_per_s"] = row["flops"] / row["s"] / 1e9
        print(f"| {row['what']} | {row['s']:.3f} | {row['it_per_s']:.2f} | {row['flops'] / 1e9:.2f} | {row['gflop_per_s']:.1f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine, "args": vars(args), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
