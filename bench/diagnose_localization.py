"""Does the batch a snippet is normalised with decide what the classifier sees?

For a trained classifier checkpoint, on the datamodule's VALIDATION videos only (never a test
set), computes every snippet's logits and features in two batch contexts:

- ``per_video``: one video's snippets form one batch (what localization does);
- ``mixed``: snippets of all validation videos, shuffled, in batches of ``--mixed-batch``
  (what training does).

and reports, per context, the head's snippet accuracy (global colour classes) and the
nearest-demo-snippet localization mIoU/accuracy over the validation pairs (the protocol's
pairs, one repeat). With batch statistics in BatchNorm (``model.net.norm=batch``) the two
contexts differ; with a per-snippet norm (group/instance) or running statistics they must agree.

Where the nearest-demo-snippet rule loses what the features know (per_video context only):

- ``loc_cosine_*`` / ``loc_logits_*``: the same rule on L2-normalised features, or on the head's
  logits, in place of the Euclidean feature distance;
- ``head_in_task_miou``: the head's argmax among the episode task's own colours, per video;
- ``head_in_task_acc_by_quarter`` / ``loc_acc_by_quarter``: the accuracy of that head and of the
  rule by the quarter of its step a snippet lies in (0: the step's first quarter, when the arm sets off).

    .venv/bin/python bench/diagnose_localization.py --ckpt /tmp/lfo_cls_a2000/checkpoints/last.ckpt \
        --data-dir data

The datamodule is rebuilt from the checkpoint's own data hyper-parameters (so the same dataset
file), with ``--val-videos-per-task`` validation videos per task taken from the training part.
Note: a checkpoint trained with ``val_videos_per_task=0`` (or before that key existed) saw those
videos in training; the script says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch

from lfo.data.episodes import evaluation_pairs, local_labels, to_unit_float
from lfo.data.reacher_datamodule import ReacherDataModule
from lfo.metrics import pair_metrics
from lfo.models.classifier_module import ClassifierLocalizer, nearest_snippet_labels, nearest_snippet_pair_metrics


@torch.no_grad()
def per_video_outputs(net, videos, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(logits, features) of each video, its snippets as one batch."""
    outputs = []
    for video in videos:
        features = net.features(to_unit_float(video.items()).to(device))
        outputs.append((net.head(features), features))
    return outputs


@torch.no_grad()
def mixed_outputs(net, videos, batch_size: int, rng: np.random.Generator, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(logits, features) of each video, its snippets normalised among shuffled snippets of all videos."""
    index = np.array([(v, s) for v, video in enumerate(videos) for s in range(len(video))])
    index = index[rng.permutation(len(index))]
    features = [[None] * len(video) for video in videos]
    for start in range(0, len(index), batch_size):
        chunk = index[start : start + batch_size]
        x = torch.cat([videos[v].items(np.array([s])) for v, s in chunk])
        f = net.features(to_unit_float(x).to(device))
        for (v, s), row in zip(chunk, f):
            features[v][s] = row
    outputs = []
    for rows in features:
        f = torch.stack(rows)
        outputs.append((net.head(f), f))
    return outputs


def head_accuracy(outputs, videos, class_of_colour: dict[int, int]) -> float:
    correct = total = 0
    for (logits, _), video in zip(outputs, videos):
        target = torch.tensor([class_of_colour.get(int(c), -1) for c in video.labels], device=logits.device)
        known = target >= 0
        correct += int((logits.argmax(1) == target)[known].sum())
        total += int(known.sum())
    return correct / max(total, 1)


EMBEDDINGS = {
    "features": lambda logits, features: features,
    "cosine": lambda logits, features: torch.nn.functional.normalize(features, dim=1),
    "logits": lambda logits, features: logits,
}


def localization(outputs, videos, pairs, embedding: str = "features") -> dict[str, float]:
    embedded = [EMBEDDINGS[embedding](logits, features) for logits, features in outputs]
    records = [nearest_snippet_pair_metrics(pair, videos, embedded) for pair in pairs]
    return {key: float(np.nanmean([r[key] for r in records])) for key in ("miou", "acc")}


def step_quarters(labels: np.ndarray) -> np.ndarray:
    """Each snippet's quarter (0..3) of the run of equal labels (the step) it lies in."""
    quarters = np.zeros(len(labels), dtype=np.int64)
    start = 0
    for end in range(1, len(labels) + 1):
        if end == len(labels) or labels[end] != labels[start]:
            quarters[start:end] = np.minimum(4 * (np.arange(end - start) + 0.5) / (end - start), 3).astype(np.int64)
            start = end
    return quarters


def quarter_accuracies(hits: list[tuple[np.ndarray, np.ndarray]]) -> list[float]:
    """(correct, quarter) arrays -> the accuracy in each quarter."""
    correct, quarter = (np.concatenate(parts) for parts in zip(*hits))
    return [float(correct[quarter == q].mean()) if (quarter == q).any() else float("nan") for q in range(4)]


def head_in_task(outputs, videos, class_of_colour, task_classes) -> dict[str, object]:
    """The head restricted to each video's task colours: mIoU per video, and accuracy by quarter of step."""
    mious, hits = [], []
    for (logits, _), video in zip(outputs, videos):
        colours = task_classes[video.task_id]
        local = logits[:, [class_of_colour[c] for c in colours]].argmax(1).cpu().numpy()
        target = local_labels(video.labels, colours)
        mious.append(pair_metrics(local, target)["miou"])
        known = target >= 0
        hits.append(((local == target)[known], step_quarters(video.labels)[known]))
    return {"head_in_task_miou": float(np.mean(mious)), "head_in_task_acc_by_quarter": quarter_accuracies(hits)}


def localization_by_quarter(outputs, videos, pairs) -> list[float]:
    """Accuracy of the nearest-demo-snippet rule (Euclidean features) by quarter of step."""
    hits = []
    for pair in pairs:
        support, query = outputs[pair.demo][1], outputs[pair.target][1]
        support_y = torch.as_tensor(local_labels(videos[pair.demo].labels, pair.class_order), device=support.device)
        pred, _ = nearest_snippet_labels(support, support_y, query, len(pair.class_order))
        target = local_labels(videos[pair.target].labels, pair.class_order)
        known = target >= 0
        hits.append(((pred.cpu().numpy() == target)[known], step_quarters(videos[pair.target].labels)[known]))
    return quarter_accuracies(hits)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--data-dir", default=None, help="default: the checkpoint's data_dir")
    parser.add_argument("--val-videos-per-task", type=int, default=4)
    parser.add_argument("--mixed-batch", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--videos", choices=("val", "train"), default="val",
        help="val: the validation videos; train: as many training videos (seeded draw), for the generalization gap",
    )
    parser.add_argument(
        "--hflip", action="store_true",
        help="mirror every frame left-right: the reached colour (the label) is unchanged, the layout is new",
    )
    parser.add_argument("--json", default=None, help="also write the numbers here")
    args = parser.parse_args()

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    checkpoint = torch.load(args.ckpt, map_location="cpu", weights_only=True)
    trained_with_val = int(checkpoint.get("datamodule_hyper_parameters", {}).get("val_videos_per_task", 0))
    overrides = {"data_dir": args.data_dir} if args.data_dir else {}
    datamodule = ReacherDataModule.from_checkpoint(checkpoint, val_videos_per_task=args.val_videos_per_task, **overrides)
    datamodule.setup("validate")
    module = ClassifierLocalizer.load_from_checkpoint(args.ckpt, map_location="cpu", weights_only=True).to(device)
    module.eval()  # matters only for norm=running; batch/group/instance ignore the mode
    net, videos = module.net, datamodule.val_videos
    if args.videos == "train":
        rng = np.random.default_rng((args.seed, 1))
        chosen = np.sort(rng.choice(len(datamodule.train_videos), size=len(videos), replace=False))
        videos = [datamodule.train_videos[i] for i in chosen]
    if args.hflip:
        videos = [dataclasses.replace(v, frames=np.ascontiguousarray(v.frames[:, :, ::-1])) for v in videos]
    class_of_colour = {colour: c for c, colour in enumerate(datamodule.train_classes)}
    pairs = evaluation_pairs(
        videos, 1, datamodule.hparams.val_max_pairs_per_task, datamodule.hparams.seed, datamodule.train_task_classes
    )
    contexts = {
        "per_video": per_video_outputs(net, videos, device),
        "mixed": mixed_outputs(net, videos, args.mixed_batch, np.random.default_rng(args.seed), device),
    }
    result = {
        "ckpt": args.ckpt,
        "global_step": int(checkpoint["global_step"]),
        "norm": module.hparams.net.get("norm", "batch"),
        "on": args.videos,
        "hflip": args.hflip,
        "videos": len(videos),
        "snippets": int(sum(len(v) for v in videos)),
        "pairs": len(pairs),
        "videos_seen_in_training": args.videos == "train" or trained_with_val != args.val_videos_per_task,
    }
    for name, outputs in contexts.items():
        result[f"{name}/head_acc"] = head_accuracy(outputs, videos, class_of_colour)
        for key, value in localization(outputs, videos, pairs).items():
            result[f"{name}/loc_{key}"] = value
    per_video = contexts["per_video"]
    for embedding in ("cosine", "logits"):
        for key, value in localization(per_video, videos, pairs, embedding).items():
            result[f"per_video/loc_{embedding}_{key}"] = value
    result.update({f"per_video/{k}": v for k, v in
                   head_in_task(per_video, videos, class_of_colour, datamodule.train_task_classes).items()})
    result["per_video/loc_acc_by_quarter"] = localization_by_quarter(per_video, videos, pairs)
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
