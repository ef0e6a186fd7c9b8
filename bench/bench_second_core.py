"""Is the second CPU core free? One single-thread torch job alone, then two at once, as processes.

    .venv/bin/python bench/bench_second_core.py [--matmuls 3000]

Prints both wall times and the throughput gain of two jobs over one (2.0x: a free second core;
1.0x: none). A worker thread or process for g (``ppo.embed_ahead``) can gain only what this shows.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import torch


def _job(matmuls: int, barrier, results) -> None:
    torch.set_num_threads(1)
    a = torch.rand(256, 256)
    barrier.wait()  # after the start-up (spawn, torch import), so the timed loops overlap
    start = time.perf_counter()
    for _ in range(matmuls):
        a @ a
    results.put(time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matmuls", type=int, default=3000, help="256x256 matmuls per job")
    args = parser.parse_args()
    context = multiprocessing.get_context("spawn")
    results = context.Queue()

    def run(n_jobs: int) -> list[float]:
        barrier = context.Barrier(n_jobs)
        jobs = [context.Process(target=_job, args=(args.matmuls, barrier, results)) for _ in range(n_jobs)]
        for job in jobs:
            job.start()
        times = [results.get() for _ in jobs]
        for job in jobs:
            job.join()
        return times

    alone, together = run(1)[0], run(2)
    print(f"one job alone: {alone:.2f} s; two at once: {together[0]:.2f} / {together[1]:.2f} s; "
          f"throughput gain {2 * alone / max(together):.2f}x")


if __name__ == "__main__":
    main()
