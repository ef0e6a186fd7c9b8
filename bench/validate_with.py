"""Validate a localizer checkpoint with some model settings changed (no training, no test set).

    .venv/bin/python bench/validate_with.py --ckpt MAML.ckpt --data-dir data \
        --set inner_params=all inner_lr=0.005 eval_inner_steps=20 [--data val_max_pairs_per_task=5]

Loads the checkpoint with the given `model` hyper-parameters overridden (values parsed as YAML:
numbers, booleans, null, lists) and runs Lightning's `validate` on the checkpoint's own datamodule
(its `data` hyper-parameters, with `--data` overrides): `val/*` and, where the data config names
them, `val_unseen/*`. For instance: how a head-only MAML checkpoint does when every weight adapts
on the demo at evaluation. Prints the metrics as one JSON line.
"""

from __future__ import annotations

import argparse
import json

import lightning as L
import torch
import yaml

from lfo.data.reacher_datamodule import ReacherDataModule
from lfo.runs import load_module


def _assignments(items: list[str], flag: str) -> dict:
    parsed = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag}: expected key=value, got {item!r}")
        parsed[key] = yaml.safe_load(value)
    return parsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--data-dir", default=None, help="default: the checkpoint's data_dir")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="model hyper-parameters")
    parser.add_argument("--data", nargs="*", default=[], metavar="KEY=VALUE", help="data hyper-parameters")
    args = parser.parse_args()

    checkpoint = torch.load(args.ckpt, map_location="cpu", weights_only=True)
    data_overrides = _assignments(args.data, "--data")
    datamodule = ReacherDataModule.from_checkpoint(
        checkpoint, **{**data_overrides, **({"data_dir": args.data_dir} if args.data_dir else {})})
    overrides = _assignments(args.set, "--set")
    module = load_module(args.ckpt, **overrides)
    trainer = L.Trainer(accelerator="auto", devices=1, logger=False, enable_progress_bar=False,
                        enable_checkpointing=False, inference_mode=False)
    results = trainer.validate(module, datamodule=datamodule, verbose=False)
    metrics = {key: round(float(value), 4) for result in results for key, value in result.items()}
    print(json.dumps({"ckpt": args.ckpt, "set": overrides, "data": data_overrides, **metrics}))


if __name__ == "__main__":
    main()
