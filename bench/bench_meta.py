"""Speed of one meta-iteration of `MetaLocalizer` against plain batched passes of the same network.

    .venv/bin/python bench/bench_meta.py [--episodes 4] [--snippets 25] [--iters 5] [--device cpu]

For MAML second order, MAML first order, MAML adapting the head only, and Reptile (meta-batch `--episodes`, `--snippets` demo and
target snippets each, the paper's 3D CNN), one meta-iteration = `training_step` + backward + Adam
step, exactly what the Trainer runs; one evaluation pair = adapting on one demo and labelling
one target, what validation and the test protocol pay per pair. FLOPs are counted by `torch.utils.flop_counter` (matmuls and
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
    "maml, 2nd order, head only": dict(algorithm="maml", first_order=False, inner_params="head"),
    "reptile (5 steps on demo+target; eval 10 on demo)": dict(
        algorithm="reptile", inner_lr=0.01, inner_steps=5, eval_inner_steps=10
    ),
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
    """(wall seconds, process CPU seconds) per call. CPU seconds (all threads) are the robust
    figure on a shared machine: other processes stretch the wall time, not our CPU time."""
    fn()  # warm-up (allocator, kernels)
    _sync(device)
    start, start_cpu = time.perf_counter(), time.process_time()
    for _ in range(iters):
        fn()
    _sync(device)
    return (time.perf_counter() - start) / iters, (time.process_time() - start_cpu) / iters


def _flops(fn):
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def _row(what, fn, iters, device):
    wall, cpu = _time(fn, iters, device)
    flops = _flops(fn)
    return {"what": what, "s": wall, "cpu_s": cpu, "it_per_s": 1 / wall, "flops": flops,
            "gflop_per_s": flops / wall / 1e9, "gflop_per_cpu_s": flops / cpu / 1e9}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--snippets", type=int, default=25)
    parser.add_argument("--inner-steps", type=int, default=3)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", default=None, help="also write the rows here")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (on a shared machine 1 avoids OpenMP spinning)"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    batch = _episode_batch(args.episodes, args.snippets, 2, device)
    rows = []

    for name, setting in SETTINGS.items():
        setting = {"inner_steps": args.inner_steps, **setting}
        module = MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, **setting).to(device)
        optimizer = module.configure_optimizers()

        def meta_iteration():
            optimizer.zero_grad(set_to_none=True)
            module.training_step(batch, 0).backward()
            optimizer.step()

        module.log = lambda *a, **k: None  # no Trainer attached: logging is a no-op here
        rows.append(_row(f"meta-iteration, {name}", meta_iteration, args.iters, device))

        def evaluate_episode():  # what validation/test pay per (demo, target) pair
            module.localize(batch["support_x"][0], batch["support_y"][0], batch["query_x"][0])

        rows.append(_row(f"evaluation pair, {name}", evaluate_episode, args.iters, device))

    net = module.net
    all_snippets = torch.cat([batch["support_x"].flatten(0, 1), batch["query_x"].flatten(0, 1)])

    def forward():
        with torch.no_grad():
            net(all_snippets)

    def forward_backward():
        net.zero_grad(set_to_none=True)
        net(all_snippets).logsumexp(-1).sum().backward()

    for name, fn in (("forward", forward), ("forward+backward", forward_backward)):
        rows.append(_row(f"plain {name}, {len(all_snippets)} snippets (one batch)", fn, args.iters, device))

    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}"
    if device.type == "cuda":
        machine = torch.cuda.get_device_name(device)
    print(f"\n{machine}; meta-batch {args.episodes}, {args.snippets}+{args.snippets} snippets, {args.inner_steps} inner steps\n")
    print("| what | wall s / it | it / s | CPU s / it | GFLOP / it | GFLOP/s (wall) | GFLOP per CPU s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['what']} | {r['s']:.3f} | {r['it_per_s']:.2f} | {r['cpu_s']:.3f} | {r['flops'] / 1e9:.2f} "
            f"| {r['gflop_per_s']:.1f} | {r['gflop_per_cpu_s']:.1f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine, "args": vars(args), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
