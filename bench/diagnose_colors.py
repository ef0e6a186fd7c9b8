"""Which colours does a classifier's feature space tell apart? Per task, per layer, on validation.

    .venv/bin/python bench/diagnose_colors.py --ckpt CLASSIFIER.ckpt --data-dir data \
        [--unseen-val-colors 8 9 10 11] [--layers fc] [--json OUT.json]

For a classifier checkpoint (`model=classifier`), on the VALIDATION videos only (`val`, and
`val_unseen` when the checkpoint's data config or `--unseen-val-colors` names its colours; never a
test set), labels every target snippet by its nearest demo snippet, as the classifier column is
scored, with the features of each chosen layer of the backbone: `block1` .. `block3` (a conv
block's output, flattened) and `fc` (the 256-d features the column uses). Prints the mIoU per
validation set, task (with the hues of its colours) and layer, one repeat of at most
`--max-pairs` ordered pairs per task.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from lfo.data.episodes import evaluation_pairs, to_unit_float
from lfo.data.reacher_datamodule import UNSEEN_VAL_SET, ReacherDataModule
from lfo.envs.colors import color_hue
from lfo.models.classifier_module import ClassifierLocalizer, nearest_snippet_pair_metrics

# the backbone's ReLUs in order: after each conv block, then after the FC layer
LAYERS = ("block1", "block2", "block3", "fc")


@torch.no_grad()
def layer_features(backbone: torch.nn.Sequential, snippets: torch.Tensor, layers: list[str]) -> dict[str, torch.Tensor]:
    """One video's snippets (one batch, as in evaluation) -> {layer: (N, D) features}."""
    relus = [i for i, module in enumerate(backbone) if isinstance(module, torch.nn.ReLU)]
    wanted = {i: name for i, name in zip(relus, LAYERS) if name in layers}
    out, h = {}, to_unit_float(snippets)
    for i, module in enumerate(backbone):
        h = module(h)
        if i in wanted:
            out[wanted[i]] = h.flatten(1)
        if len(out) == len(wanted):
            break
    return out


def per_task_miou(videos, task_classes, features, layer: str, max_pairs: int, seed: int) -> dict[int, float]:
    scores: dict[int, list[float]] = {}
    of_layer = [f[layer] for f in features]
    for pair in evaluation_pairs(videos, 1, max_pairs, seed, task_classes):
        miou = nearest_snippet_pair_metrics(pair, videos, of_layer)["miou"]
        scores.setdefault(int(videos[pair.demo].task_id), []).append(miou)
    return {task: float(np.nanmean(values)) for task, values in sorted(scores.items())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--data-dir", default=None, help="default: the checkpoint's data_dir")
    parser.add_argument("--unseen-val-colors", type=int, nargs="*", default=None,
                        help="colour ids of the val_unseen set (default: the checkpoint's data.unseen_val_colors)")
    parser.add_argument("--layers", nargs="+", default=list(LAYERS), choices=LAYERS)
    parser.add_argument("--max-pairs", type=int, default=20)
    parser.add_argument("--json", default=None, help="also write the numbers here")
    args = parser.parse_args()

    checkpoint = torch.load(args.ckpt, map_location="cpu", weights_only=True)
    overrides = {"data_dir": args.data_dir} if args.data_dir else {}
    if args.unseen_val_colors is not None:
        overrides["unseen_val_colors"] = args.unseen_val_colors
    datamodule = ReacherDataModule.from_checkpoint(checkpoint, **overrides)
    datamodule.setup("validate")
    module = ClassifierLocalizer.load_from_checkpoint(args.ckpt, map_location="cpu", weights_only=True).eval()
    sets = {"val": (datamodule.val_videos, datamodule.train_task_classes)}
    if datamodule.unseen_val_cfg is not None:
        sets[UNSEEN_VAL_SET] = datamodule.unseen_val_set()

    rows = []
    for name, (videos, task_classes) in sets.items():
        features = [layer_features(module.net.backbone, video.items(), args.layers) for video in videos]
        for layer in args.layers:
            for task, miou in per_task_miou(videos, task_classes, features, layer, args.max_pairs,
                                            datamodule.hparams.seed).items():
                rows.append({"set": name, "layer": layer, "task": task,
                             "hues": [round(color_hue(c)) for c in task_classes[task]], "miou": miou})
    print(f"| set | task | hues | {' | '.join(args.layers)} |\n|---|---|---|{'---|' * len(args.layers)}")
    for name in sets:
        for task in sorted({r["task"] for r in rows if r["set"] == name}):
            cells = {r["layer"]: r for r in rows if r["set"] == name and r["task"] == task}
            hues = " / ".join(f"{h}°" for h in cells[args.layers[0]]["hues"])
            values = " | ".join(f"{cells[layer]['miou']:.3f}" for layer in args.layers)
            print(f"| {name} | {task} | {hues} | {values} |")
        means = [np.mean([r["miou"] for r in rows if r["set"] == name and r["layer"] == layer]) for layer in args.layers]
        print(f"| {name} | mean | | {' | '.join(f'{m:.3f}' for m in means)} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"ckpt": args.ckpt, "global_step": int(checkpoint["global_step"]), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
