"""Seconds per head-only MAML iteration with recoloured episodes, by torch threads and DataLoader workers.

Each configuration ``THREADS:WORKERS`` trains ``model=maml_cnn3d_head`` on preset A with
``data.recolor_targets`` (the ``table1_a_recolored`` column) from a classifier checkpoint, through
``train.py``, for ``--short`` and then ``--long`` iterations with no validation or test. The time per
iteration is the difference of the two runs' wall times over ``long - short``, so start-up and the
checkpoint's loading cancel. The configurations alternate within each of ``--rounds`` rounds (the
machine is shared and noisy); the ratios are against the first configuration, round by round.

Training episodes are a function of (seed, index) alone (``lfo.data.episodes``), so every
configuration trains on the same episodes: a worker only moves their rendering to another process.

    .venv/bin/python bench/bench_meta_workers.py --data-dir DATA --init-from CLASSIFIER.ckpt \
        [--configs 2:0 2:1 1:1] [--rounds 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_seconds(threads: int, workers: int, steps: int, args, output_dir: Path) -> float:
    """Wall seconds of one ``train.py`` run of ``steps`` meta-iterations."""
    command = [
        sys.executable, "train.py", "model=maml_cnn3d_head", "data=reacher", "data.preset=a", "data.augment=true",
        f"data.recolor_targets={args.recolor}", f"data.num_workers={workers}", f"model.init_from={args.init_from}",
        f"trainer.max_steps={steps}", "trainer.val_check_interval=1000", "trainer.limit_val_batches=0",
        "trainer.num_sanity_val_steps=0", "+trainer.limit_test_batches=0", "callbacks.progress_bar=null",
        f"seed={args.seed}", f"paths.data_dir={args.data_dir}", f"paths.output_dir={output_dir}",
        f"hydra.run.dir={output_dir}/hydra",
    ]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    began = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - began
    if done.returncode != 0:
        raise SystemExit(f"train.py failed ({threads} threads, {workers} workers, {steps} steps):\n{done.stderr[-3000:]}")
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--init-from", required=True, help="a classifier checkpoint (model.init_from)")
    parser.add_argument("--configs", nargs="+", default=["2:0", "2:1", "1:1"], help="THREADS:WORKERS each")
    parser.add_argument("--short", type=int, default=2)
    parser.add_argument("--long", type=int, default=42)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--recolor", type=float, default=0.5, help="data.recolor_targets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.long <= args.short:
        parser.error("--long must exceed --short")
    configs = [tuple(int(n) for n in c.split(":")) for c in args.configs]

    per_iteration: dict[str, list[float]] = {c: [] for c in args.configs}
    with tempfile.TemporaryDirectory() as scratch:
        for round_index in range(args.rounds):
            for name, (threads, workers) in zip(args.configs, configs):
                out = Path(scratch) / f"r{round_index}_{threads}_{workers}"
                short = run_seconds(threads, workers, args.short, args, out / "short")
                long = run_seconds(threads, workers, args.long, args, out / "long")
                per_iteration[name].append((long - short) / (args.long - args.short))
                print(f"round {round_index}: {threads} threads, {workers} workers: "
                      f"{per_iteration[name][-1]:.3f} s per iteration", flush=True)
    first = args.configs[0]
    result = {
        "recolor_targets": args.recolor, "iterations": [args.short, args.long], "rounds": args.rounds,
        "seconds_per_iteration": per_iteration,
        f"ratio_to_{first}": {name: [s / f for s, f in zip(values, per_iteration[first])]
                              for name, values in per_iteration.items()},
    }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
