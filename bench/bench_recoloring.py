"""What target recolouring (``data.recolor_targets``) costs per training episode.

Builds preset A's training episodes (the datamodule as ``table1_a`` configures it) with and
without recolouring, alternating the two in blocks of ``--block`` episodes, and prints the seconds
per episode of each and their ratio. A meta-batch holds ``data.meta_batch_size`` (4) episodes.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_recoloring.py --data-dir data [--episodes 40] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--episodes", type=int, default=40, help="episodes timed per condition")
    parser.add_argument("--block", type=int, default=5, help="episodes per condition before switching")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from lfo.data.reacher_datamodule import ReacherDataModule

    datasets = {}
    for name, fraction in (("stored", 0.0), ("recoloured", 1.0)):
        datamodule = ReacherDataModule(data_dir=args.data_dir, preset="a", augment=True,
                                       unseen_val_colors=[8, 9, 10, 11], recolor_targets=fraction)
        datamodule.prepare_data()
        datamodule.setup("fit")
        datasets[name] = datamodule.train_dataloader().dataset
        datasets[name][0]  # the renderer's start-up is outside the timing
    seconds = {name: 0.0 for name in datasets}
    for start in range(0, args.episodes, args.block):
        for name, dataset in datasets.items():
            began = time.perf_counter()
            for index in range(start + 1, min(start + 1 + args.block, args.episodes + 1)):
                dataset[index]
            seconds[name] += time.perf_counter() - began
    per_episode = {name: s / args.episodes for name, s in seconds.items()}
    result = {"episodes": args.episodes, "seconds_per_episode": per_episode,
              "ratio": per_episode["recoloured"] / per_episode["stored"],
              "added_seconds_per_meta_batch_of_4": 4 * (per_episode["recoloured"] - per_episode["stored"])}
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
