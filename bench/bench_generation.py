"""Reacher video generation: frames/s with 1 and 2 worker processes, read speed of lzf vs gzip,
expert acceptance rates, and optionally the wall time of a whole preset.

    .venv/bin/python bench/bench_generation.py [--videos-per-task 4] [--workers 1 2]
        [--acceptance 200] [--full-preset A] [--json out.json]

Generation: preset A's 6 training tasks with ``--videos-per-task`` videos each, written to a
temporary HDF5 file by ``generate_dataset`` (everything counted: workers' start-up, rendering,
compression, writing), once per worker count, same seed, so each run makes the same frames.
``frames_per_cpu_s`` divides by the CPU time of this process and its workers: on a machine shared
with other jobs it says what the generator would do on cores of its own.
Read speed: ``VideoStore.load("train")`` of that file, then of a gzip copy of it.
Acceptance: the first attempt of ``--acceptance`` demos per expert setting, judged by the
original rule (finished within 500 frames, every subtask longer than 50 frames), rendered off.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from lfo.data.reacher_videos import (
    VideoStore,
    _record_demo,
    _worker_env,
    draw_attempt,
    generate_dataset,
    plan_jobs,
    resolve_config,
    split_plans,
)
from lfo.envs.experts import make_expert

ACCEPTANCE_SETTINGS = {
    "pd, 2 joints, 2 goals (A)": dict(preset="A"),
    "pd, 2 joints, 3 goals (B)": dict(preset="B"),
    "pd, 3 joints, 2 goals": dict(preset="A", n_joints=3),
    "underdamped, 2 joints, 2 goals": dict(preset="A", expert="underdamped"),
    "pd, 2 joints, 2 goals, original start (min_start_distance 0)": dict(preset="A", min_start_distance=0.0),
}


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (the pool's workers)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def bench_generation(videos_per_task: int, worker_counts: list[int], work_dir: Path) -> tuple[list[dict], Path]:
    config = {"preset": "A", "videos_per_task": videos_per_task, "unseen_videos_per_task": 0}
    rows, path = [], None
    for n_workers in worker_counts:
        path = work_dir / f"generation_{n_workers}.h5"
        started, cpu_started = time.perf_counter(), cpu_seconds()
        manifest = generate_dataset(config, path, n_workers=n_workers, progress=False)
        seconds, cpu = time.perf_counter() - started, cpu_seconds() - cpu_started
        frames = manifest["splits"]["train"]["n_frames"]
        rows.append({"workers": n_workers, "videos": manifest["splits"]["train"]["n_videos"],
                     "frames": frames, "seconds": round(seconds, 2), "frames_per_s": round(frames / seconds, 1),
                     "cpu_seconds": round(cpu, 2), "frames_per_cpu_s": round(frames / cpu, 1)})
    return rows, path


def bench_reading(path: Path, work_dir: Path) -> list[dict]:
    import h5py

    gzip_path = work_dir / "gzip.h5"
    with h5py.File(path, "r") as source, h5py.File(gzip_path, "w") as target:
        for key, value in source.attrs.items():
            target.attrs[key] = value
        for split in source:
            group = target.create_group(split)
            for key, dataset in source[split].items():
                kwargs = {"chunks": dataset.chunks, "compression": "gzip", "maxshape": (None, *dataset.shape[1:])} if dataset.chunks else {}
                group.create_dataset(key, data=dataset[()], **kwargs)
    rows = []
    for name, file in (("lzf", path), ("gzip", gzip_path)):
        store = VideoStore(file)
        started, cpu_started = time.perf_counter(), time.process_time()
        videos = store.load("train")
        seconds, cpu = time.perf_counter() - started, time.process_time() - cpu_started
        frames = sum(len(v) for v in videos)
        rows.append({"compression": name, "file_mb": round(file.stat().st_size / 2**20, 1),
                     "raw_mb": round(frames * 64 * 64 * 3 / 2**20, 1), "load_seconds": round(seconds, 3),
                     "frames_per_s": round(frames / seconds), "cpu_seconds": round(cpu, 3),
                     "frames_per_cpu_s": round(frames / cpu)})
    return rows


def bench_acceptance(n_demos: int) -> list[dict]:
    rows = []
    for name, overrides in ACCEPTANCE_SETTINGS.items():
        config = resolve_config({**overrides, "videos_per_task": n_demos, "unseen_videos_per_task": 0})
        plan = split_plans(config)[0]
        jobs = plan_jobs(config, plan, 0)
        jobs = [jobs[i] for i in np.linspace(0, len(jobs) - 1, n_demos).astype(int)]  # spread over tasks
        env = _worker_env(config, plan["n_joints"])
        expert = make_expert(plan["expert"], plan["n_joints"])
        lengths, accepted = [], 0
        for job in jobs:
            shown, order, env_seed = draw_attempt(job, 0)
            demo = _record_demo(env, expert, config, shown, order, env_seed, render=False)
            accepted += demo is not None
            if demo is not None:
                lengths.append(len(demo[1]))
        rows.append({"setting": name, "demos": len(jobs), "accepted": accepted,
                     "acceptance": round(accepted / len(jobs), 4),
                     "mean_frames_accepted": round(float(np.mean(lengths)), 1) if lengths else None})
    return rows


def bench_full_preset(preset: str, n_workers: int, work_dir: Path) -> dict:
    started, cpu_started = time.perf_counter(), cpu_seconds()
    manifest = generate_dataset({"preset": preset}, work_dir / f"full_{preset}.h5", n_workers=n_workers, progress=True)
    seconds, cpu = time.perf_counter() - started, cpu_seconds() - cpu_started
    frames = sum(s["n_frames"] for s in manifest["splits"].values())
    videos = sum(s["n_videos"] for s in manifest["splits"].values())
    rejected = sum(s["rejected"] for s in manifest["splits"].values())
    return {"preset": preset, "workers": n_workers, "videos": videos, "frames": frames, "rejected": rejected,
            "seconds": round(seconds, 1), "frames_per_s": round(frames / seconds, 1),
            "cpu_seconds": round(cpu, 1), "frames_per_cpu_s": round(frames / cpu, 1),
            "file_mb": round((work_dir / f"full_{preset}.h5").stat().st_size / 2**20, 1)}


def markdown(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(row[k]) for k in keys) + " |" for row in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos-per-task", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--acceptance", type=int, default=0, help="demos per expert setting (0: skip)")
    parser.add_argument("--full-preset", default=None, help="also time the whole preset (e.g. A)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    results = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
               "load_average_at_start": os.getloadavg()}
    print(f"machine: {results['machine']}; load average at start {results['load_average_at_start']}")
    with tempfile.TemporaryDirectory(prefix="lfo_bench_generation_") as tmp:
        work_dir = Path(tmp)
        results["generation"], path = bench_generation(args.videos_per_task, args.workers, work_dir)
        print("\nGeneration, preset A training tasks:\n" + markdown(results["generation"]))
        results["reading"] = bench_reading(path, work_dir)
        print("\nLoading the split into memory:\n" + markdown(results["reading"]))
        if args.acceptance:
            results["acceptance"] = bench_acceptance(args.acceptance)
            print("\nExpert acceptance (original rejection rule, first attempt):\n" + markdown(results["acceptance"]))
        if args.full_preset:
            results["full_preset"] = bench_full_preset(args.full_preset, max(args.workers), work_dir)
            print("\nWhole preset:\n" + markdown([results["full_preset"]]))
    results["load_average_at_end"] = os.getloadavg()
    print(f"\nload average at end {results['load_average_at_end']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
