"""Which of several PPO runs on one reward ``ppo.restarts`` would keep, had it chosen at each of
several step counts: the learned return (SB3's ``rollout/ep_rew_mean``, the mean over the last
100 training episodes) of each run at the last rollout at or before each step count, read from the
``progress.csv`` each run writes. What ``ppo.restart_select_at`` would choose, from finished runs.

    .venv/bin/python bench/restart_choice_over_steps.py --runs RUN_A/ppo/final/ppo_subtask_0 \
        RUN_B/ppo/final/ppo_subtask_0 --steps 50000 100000 150000 200000 [--json OUT.json]

The last column (``end``) is the choice at each run's last rollout: what ``ppo.restarts`` keeps.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path


def learned_returns(policy_dir: str | Path) -> list[tuple[int, float]]:
    """``(steps, learned return)`` per logged rollout of one run, from its ``progress.csv``."""
    path = Path(policy_dir) / "progress.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no progress.csv (train_ppo writes it in the policy folder)")
    with open(path, newline="") as f:
        rows = [row for row in csv.DictReader(f) if row.get("rollout/ep_rew_mean")]
    if not rows:
        raise ValueError(f"{path}: no rows with rollout/ep_rew_mean")
    return [(int(float(row["time/total_timesteps"])), float(row["rollout/ep_rew_mean"])) for row in rows]


def return_at(series: list[tuple[int, float]], steps: int | None) -> float:
    """The learned return at the last rollout at or before ``steps`` (None: the last rollout)."""
    before = [value for at, value in series if steps is None or at <= steps]
    if not before:
        raise ValueError(f"no rollout logged by step {steps}")
    return before[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True, help="policy folders of the runs, restart 0 first")
    parser.add_argument("--steps", nargs="+", type=int, required=True, help="step counts to choose at")
    parser.add_argument("--json", help="write the table here")
    args = parser.parse_args()
    series = [learned_returns(run) for run in args.runs]
    table = []
    for steps in [*args.steps, None]:
        returns = [return_at(s, steps) for s in series]
        table.append({"steps": steps if steps is not None else "end", "returns": returns,
                      "kept": max(range(len(returns)), key=returns.__getitem__)})
    for row in table:
        print(f"{row['steps']!s:>8}: " + " / ".join(f"{r:.1f}" for r in row["returns"]) + f" -> run {row['kept']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": args.runs, "choices": table}, indent=2) + "\n")


if __name__ == "__main__":
    main()
