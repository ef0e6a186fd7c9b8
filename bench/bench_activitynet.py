"""Memory and speed of the ActivityNet loader on a file of the real size class.

    .venv/bin/python bench/bench_activitynet.py [--dir /tmp/lfo_anet_big] [--episodes 400]

Writes (once; reused while its spec is unchanged) a synthetic pair in the official layout with
~10 000 videos of ~150 x 500 float32 vectors (~3 GB, the size class of the real
sub_activitynet_v1-3.c3d.hdf5) OUTSIDE the repository, then, in a fresh process, builds the index
and draws training pseudo-task batches through ActivityNetDataModule's train_dataloader. Reports
peak RSS after the imports, after the index and after the episodes, and episodes per second,
as one JSON line (also written to <dir>/bench_result.json).

Note: a file written just before sits in the OS page cache (not counted in RSS); episodes/s then
measures warm reads.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

# ~10 000 videos (200 classes x 50, plus 40 testing and 20 missing), mean duration 40 s -> ~150 vectors
BIG_SPEC = {
    "n_classes": 200,
    "train_videos_per_class": 35,
    "val_videos_per_class": 15,
    "n_testing_videos": 40,
    "n_missing_videos": 20,
    "min_duration_s": 10.0,
    "max_duration_s": 70.0,
    "noise_pool_rows": 65536,
    "seed": 0,
}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes


def write(directory: Path) -> None:
    from lfo.data.activitynet_synthetic import SyntheticSpec, ensure_synthetic_activitynet

    start = time.perf_counter()
    features, _ = ensure_synthetic_activitynet(directory, SyntheticSpec(**BIG_SPEC))
    print(
        json.dumps(
            {
                "phase": "write",
                "features_gb": round(features.stat().st_size / 1e9, 3),
                "seconds": round(time.perf_counter() - start, 1),
                "peak_rss_mb": round(peak_rss_mb(), 1),
            }
        ),
        flush=True,
    )


def measure(directory: Path, n_episodes: int, batch_size: int, num_workers: int) -> dict:
    import torch

    from lfo.data.activitynet_datamodule import ActivityNetDataModule
    from lfo.data.activitynet_synthetic import SyntheticSpec

    torch.set_num_threads(1)
    after_imports = peak_rss_mb()
    start = time.perf_counter()
    datamodule = ActivityNetDataModule(
        synthetic_dir=str(directory),
        synthetic_spec=SyntheticSpec(**BIG_SPEC).__dict__,
        batch_size=batch_size,
        train_episodes_per_epoch=n_episodes,
        num_workers=num_workers,
    )
    datamodule.setup("fit")
    index_seconds = time.perf_counter() - start
    after_index = peak_rss_mb()

    n_vectors = 0
    start = time.perf_counter()
    for batch in datamodule.train_dataloader():
        n_vectors += int(batch["support_mask"].sum() + batch["query_mask"].sum())
    seconds = time.perf_counter() - start
    features = datamodule.features
    return {
        "phase": "measure",
        "features_gb": round(features.features_path.stat().st_size / 1e9, 3),
        "videos_indexed": len(features.lengths),
        "segments_indexed": len(features.segments),
        "index_seconds": round(index_seconds, 2),
        "episodes": n_episodes,
        "batch_size": batch_size,
        "num_workers": num_workers,
        "episodes_per_s": round(n_episodes / seconds, 1),
        "vectors_per_episode": round(n_vectors / n_episodes, 1),
        "peak_rss_mb_after_imports": round(after_imports, 1),
        "peak_rss_mb_after_index": round(after_index, 1),
        "peak_rss_mb_after_episodes": round(peak_rss_mb(), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/lfo_anet_big"))
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--phase", choices=["all", "write", "measure"], default="all")
    args = parser.parse_args()
    if args.phase in ("all", "write"):
        write(args.dir)
    if args.phase == "write":
        return
    if args.phase == "all":  # measure in a fresh process: the writer's memory must not count
        command = [sys.executable, __file__, "--phase", "measure", "--dir", str(args.dir),
                   "--episodes", str(args.episodes), "--batch-size", str(args.batch_size),
                   "--num-workers", str(args.num_workers)]
        subprocess.run(command, check=True)
        return
    result = measure(args.dir, args.episodes, args.batch_size, args.num_workers)
    print(json.dumps(result), flush=True)
    (args.dir / "bench_result.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
