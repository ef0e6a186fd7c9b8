"""Plot PPO success against steps for several policies on one figure (e.g. seeds, or with and
without the warm start), from the ``curve.csv`` each PPO run writes beside its policy.

    .venv/bin/python bench/plot_success_curves.py --curve "seed 0=RUN_0/ppo/final/ppo_subtask_1" \
        --curve "seed 1=RUN_1/ppo/final/ppo_subtask_1" --title "subtask 1" --out curves.png

Each ``--curve`` is ``LABEL=PATH``, PATH a ``curve.csv`` or the policy folder holding one.
"""

from __future__ import annotations

import argparse

from lfo.plots import save_figure, success_curve_figure
from lfo.rl.ppo import read_curve


def labelled_path(text: str) -> tuple[str, str]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=PATH, got {text!r}")
    return label, path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--curve", type=labelled_path, action="append", required=True, metavar="LABEL=PATH",
                        help="a curve.csv (or the policy folder holding it) and its legend label; repeat")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--title")
    parser.add_argument("--smooth", type=int, default=10, help="rollouts in the training success's running mean")
    args = parser.parse_args()
    labels = [label for label, _ in args.curve]
    if len(set(labels)) != len(labels):
        parser.error(f"--curve labels must differ, got {labels}")
    curves = {label: read_curve(path) for label, path in args.curve}
    path = save_figure(success_curve_figure(curves, smooth=args.smooth, title=args.title), args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
