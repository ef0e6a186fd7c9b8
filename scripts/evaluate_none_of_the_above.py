"""Evaluate a MetaLocalizer checkpoint with the none-of-the-above test set and the choices made on
validation, overriding settings the checkpoint was trained with (``eval.py`` keeps them).

    .venv/bin/python scripts/evaluate_none_of_the_above.py CKPT OUT [--threshold auto|null|0.7]
        [--data-dir data] [--preset a] [--max-pairs 20] [--augment]

Writes ``OUT/metrics.json`` and ``OUT/results/`` (the threshold sweep and the penalty choice).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import lightning as L

from lfo.callbacks.results_table import ResultsTable
from lfo.data.reacher_datamodule import ReacherDataModule
from lfo.models.meta_localizer_module import MetaLocalizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ckpt")
    parser.add_argument("out")
    parser.add_argument("--threshold", default="auto", help="auto | null | a number in (0, 1)")
    parser.add_argument("--switch-penalty", default="auto")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--preset", default="a")
    parser.add_argument("--max-pairs", type=int, default=20)
    parser.add_argument("--augment", action="store_true", help="the training augmentation (no effect on evaluation episodes)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    threshold = None if args.threshold == "null" else args.threshold if args.threshold == "auto" else float(args.threshold)
    penalty = args.switch_penalty if args.switch_penalty == "auto" else float(args.switch_penalty)

    L.seed_everything(args.seed, workers=True)
    data = ReacherDataModule(data_dir=args.data_dir, preset=args.preset, seed=args.seed, max_pairs_per_task=args.max_pairs,
                             val_max_pairs_per_task=args.max_pairs, augment=args.augment, none_test=True)
    model = MetaLocalizer.load_from_checkpoint(args.ckpt, map_location="cpu", weights_only=True,
                                               none_threshold=threshold, switch_penalty=penalty)
    out = Path(args.out)
    trainer = L.Trainer(accelerator="auto", devices=1, inference_mode=False, logger=False, enable_progress_bar=False,
                        callbacks=[ResultsTable(out / "results")])
    start = time.time()
    trainer.test(model, datamodule=data, verbose=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    metrics["wall_s"] = time.time() - start
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    print(json.dumps({k: v for k, v in metrics.items() if "std" not in k and "@" not in k
                      and ("miou" in k or "none" in k or "penalty" in k or "wall" in k)}, indent=1))


if __name__ == "__main__":
    main()
