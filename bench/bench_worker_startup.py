"""Start-up time of an embedding worker process (``ppo.embed_worker=process``), as a training run sees it.

A spawned process re-imports the parent's main module and imports the module of every function it
is sent, so what its start-up costs depends on what those modules import. This script's main
module imports ``train`` as a run's main module (train.py) does, and times each worker from its
construction to the end of its initializer (the first task, a no-op, done), ``--repeats`` times.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_worker_startup.py [--renders] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import train  # noqa: E402,F401  (what a run's worker re-imports: keep it at the top, as in train.py's case)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--renders", action="store_true", help="a worker that renders scenes (ppo.worker_renders)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from lfo.envs.reacher import MultiReacherEnv
    from lfo.models.components.reward_net import LearnedReward, TimeOrderNet
    from lfo.rl.wrappers import EmbeddingWorker

    reward = LearnedReward(TimeOrderNet())
    make_renderer = None
    if args.renders:
        env = MultiReacherEnv(render_mode="rgb_array")
        make_renderer = env.scene_renderer()
        env.close()
    seconds = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        worker = EmbeddingWorker(reward, kind="process", make_renderer=make_renderer)
        worker._started.result()  # the no-op it submits at construction: done after the initializer
        seconds.append(time.perf_counter() - start)
        worker.executor.shutdown(wait=True)  # the next one must not overlap this one's teardown
        print(f"worker process ready after {seconds[-1]:.2f} s", flush=True)
    result = {"renders": args.renders, "seconds": seconds, "median_s": sorted(seconds)[len(seconds) // 2]}
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
