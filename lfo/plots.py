"""Figures lfo writes beside a run: segmentation "barcodes", cumulative-reward and success curves.

- `barcode_figure`: one coloured strip per label sequence (the demo, the target's ground truth,
  the target's prediction), one colour per episode-local label; grey for "none of the above" (-1).
- `cumulative_reward_figure`: the running sum of one or more per-step reward series along one
  execution, with the ground-truth subtask of each step shaded behind, as in the paper's Fig. 4.
- `success_curve_figure`: PPO's success rate against env steps, one colour per policy: the
  training episodes' success (a running mean over rollouts) and the deterministic evaluations.
- `save_figure`: PNG written to a temporary name then renamed (no half-written images).
- `log_images`: the saved PNGs to every WandbLogger among a trainer's loggers (none: nothing).

Figures are plain ``matplotlib.figure.Figure`` objects drawn by the Agg canvas, never through
pyplot: no display is needed (training callbacks, command-line tools, clusters), no global backend
is switched (a notebook keeps its inline backend and shows the returned figure), and nothing stays
registered in pyplot's figure manager.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from lfo.metrics import segments_from_labels

NONE_LABEL = -1
NONE_COLOR = (0.6, 0.6, 0.6)


def _as_labels(labels, name: str) -> np.ndarray:
    if isinstance(labels, torch.Tensor):
        labels = labels.detach().cpu().numpy()
    array = np.asarray(labels)
    if array.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d sequence of integer labels, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        if not np.all(np.equal(np.mod(array, 1), 0)):
            raise ValueError(f"{name}: expected integer labels, got {array.dtype} values")
    array = array.astype(np.int64)
    if array.size and array.min() < NONE_LABEL:
        raise ValueError(f"{name}: labels must be >= {NONE_LABEL} (-1 = none of the above), got {array.min()}")
    return array


def default_label_colors(n_labels: int) -> list[tuple[float, float, float]]:
    """Distinct colours for labels 0..n-1 (tab10, then tab20 beyond ten labels)."""
    palette = matplotlib.colormaps["tab10" if n_labels <= 10 else "tab20"]
    return [tuple(palette(i % palette.N)[:3]) for i in range(n_labels)]


def barcode_figure(
    demo_labels,
    target_gt,
    target_pred,
    *,
    label_names: Sequence[str] | None = None,
    label_colors: Sequence | None = None,
    title: str | None = None,
    unit: str = "snippet",
) -> Figure:
    """Three strips: the demo's labels, the target's ground truth, the target's prediction.

    Labels are episode-local ids `0..K-1` (-1 = none of the above), one per `unit` (snippet or
    frame). `label_colors` (RGB triples in [0, 1] or matplotlib colour names) lets the reacher show
    each subtask in its target's colour; `label_names` fills the legend. The demo strip has its own
    length; the two target strips share one axis so a reader can compare them column by column.
    `target_gt` may be None (an unlabelled video): then only the demo and the prediction are drawn.
    """
    demo = _as_labels(demo_labels, "demo_labels")
    pred = _as_labels(target_pred, "target_pred")
    gt = None if target_gt is None else _as_labels(target_gt, "target_gt")
    if gt is not None and len(gt) != len(pred):
        raise ValueError(f"target_gt has {len(gt)} {unit}s but target_pred has {len(pred)}")

    n_labels = 1 + max(int(a.max()) if a.size else -1 for a in (demo, pred, gt) if a is not None)
    if label_names is not None:
        n_labels = max(n_labels, len(label_names))
    colors = list(label_colors) if label_colors is not None else default_label_colors(n_labels)
    if len(colors) < n_labels:
        raise ValueError(f"label_colors has {len(colors)} colours but the labels need {n_labels}")
    names = list(label_names) if label_names is not None else [f"label {i}" for i in range(n_labels)]
    # index 0 of the colour map is "none"; label l is drawn with index l + 1
    cmap = ListedColormap([NONE_COLOR] + [to_rgb(c) for c in colors[:n_labels]])

    rows = [("demo", demo)]
    if gt is not None:
        rows.append(("target: ground truth", gt))
    rows.append(("target: prediction", pred))
    if gt is not None and len(pred):
        accuracy = float(np.mean(gt == pred))
        rows[-1] = (f"target: prediction (acc {accuracy:.2f})", pred)

    height = 0.6 + 0.6 * len(rows)
    fig = _agg_figure(figsize=(8, height), layout="constrained")
    axes = fig.subplots(len(rows), 1, squeeze=False)
    target_length = max(len(pred), 1)
    for ax, (row_name, labels) in zip(axes[:, 0], rows):
        strip = (labels + 1)[None, :] if labels.size else np.zeros((1, 1), dtype=np.int64)
        width = max(len(labels), 1)
        ax.imshow(strip, aspect="auto", cmap=cmap, vmin=-0.5, vmax=n_labels + 0.5, interpolation="nearest",
                  extent=(0, width, 0, 1))
        ax.set_xlim(0, width if row_name == "demo" else target_length)
        ax.set_yticks([])
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(row_name, rotation=0, ha="right", va="center", fontsize=9)
    axes[-1, 0].set_xlabel(f"{unit} index")

    present = sorted({int(v) for labels in (demo, pred, gt) if labels is not None for v in labels})
    handles = [Patch(color=NONE_COLOR, label="none") if v == NONE_LABEL else Patch(color=to_rgb(colors[v]), label=names[v])
               for v in present]
    if handles:
        fig.legend(handles=handles, loc="outside upper right", ncol=min(len(handles), 6), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, x=0.01, ha="left", fontsize=10)
    return fig


def cumulative_reward_figure(
    rewards: Mapping[str, Sequence[float]],
    *,
    subtask_labels=None,
    subtask_names: Sequence[str] | None = None,
    subtask_colors: Sequence | None = None,
    title: str | None = None,
    xlabel: str = "step",
) -> Figure:
    """Running sum of each per-step reward series (`{curve name: (T,) rewards}`) along one execution.

    `subtask_labels` (T,) ints, optional: the subtask the agent was on at each step; each run of
    one subtask is shaded in its colour, so a reader sees whether a subtask's reward rises while the
    agent works on that subtask and falls afterwards.
    """
    if not rewards:
        raise ValueError("cumulative_reward_figure needs at least one reward series")
    fig = _agg_figure(figsize=(7, 3.5))
    ax = fig.subplots()
    length = 0
    for name, series in rewards.items():
        values = series.detach().cpu().numpy() if isinstance(series, torch.Tensor) else np.asarray(series)
        values = values.astype(np.float64)
        if values.ndim != 1:
            raise ValueError(f"reward series {name!r}: expected shape (T,), got {values.shape}")
        ax.plot(np.arange(1, len(values) + 1), np.cumsum(values), label=str(name))
        length = max(length, len(values))

    if subtask_labels is not None:
        labels = _as_labels(subtask_labels, "subtask_labels")
        n_subtasks = int(labels.max()) + 1 if labels.size else 0
        colors = list(subtask_colors) if subtask_colors is not None else default_label_colors(max(n_subtasks, 1))
        names = list(subtask_names) if subtask_names is not None else [f"subtask {i}" for i in range(n_subtasks)]
        shaded = set()
        for label, start, end in segments_from_labels(labels):
            if label == NONE_LABEL:
                continue
            ax.axvspan(start, end, color=to_rgb(colors[label]), alpha=0.15, lw=0,
                       label=None if label in shaded else names[label])
            shaded.add(label)
    ax.set_xlim(0, max(length, 1))
    ax.axhline(0.0, color="black", lw=0.5)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("cumulative reward")
    ax.legend(fontsize=8, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def success_curve_figure(
    curves: Mapping[str, Sequence[Mapping[str, float]]],
    *,
    smooth: int = 10,
    title: str | None = None,
) -> Figure:
    """Success rate against PPO steps, one colour per curve (`{name: rows}`; the rows of
    `lfo.rl.ppo.TrainingProgress.curve` or a `curve.csv`: `steps`, and `train_success_rate` and/or
    `eval_success_rate` where measured).

    The training episodes' success is drawn thin, as a running mean over `smooth` rollouts (one
    rollout ends only a few episodes); the deterministic evaluations, where there are any, as dots
    joined by a thick line: those are what the final 300-episode evaluation measures.
    """
    if not curves:
        raise ValueError("success_curve_figure needs at least one curve")
    if smooth < 1:
        raise ValueError(f"smooth: expected a number of rollouts >= 1, got {smooth}")
    fig = _agg_figure(figsize=(7, 3.5))
    ax = fig.subplots()
    for i, (name, rows) in enumerate(curves.items()):
        color = f"C{i % 10}"
        for key, kind in (("train_success_rate", "training"), ("eval_success_rate", "evaluation")):
            points = [(float(row["steps"]), float(row[key])) for row in rows
                      if row.get(key) is not None and np.isfinite(float(row[key]))]
            if not points:
                continue
            steps, values = np.array(points).T
            if kind == "training":
                window = min(smooth, len(values))
                values = np.convolve(values, np.ones(window) / window, mode="full")[: len(values)]
                values[: window - 1] /= np.arange(1, window) / window  # the first rows: mean of what there is
                ax.plot(steps, values, color=color, lw=0.8, alpha=0.6, label=f"{name} (training)")
            else:
                ax.plot(steps, values, color=color, lw=2.0, marker="o", ms=4, label=f"{name} (evaluation)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlim(left=0)
    ax.set_xlabel("PPO steps")
    ax.set_ylabel("success rate")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def _agg_figure(**kwargs) -> Figure:
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 100) -> Path:
    """Write `fig` as PNG to `path` (atomically: temporary name, then rename; `lfo.runs.atomic_file`)."""
    from lfo.runs import atomic_file  # lightning and hydra load only when a figure is saved

    path = Path(path)
    with atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def log_images(loggers, key: str, paths: Sequence[str | Path], step: int | None = None) -> int:
    """Log PNG files as images to each ``WandbLogger`` in ``loggers``; returns how many loggers took them.
    The CSV logger (the default in tests) has no images: the PNG files beside the run are the record."""
    from lightning.pytorch.loggers import WandbLogger

    wandb_loggers = [logger for logger in loggers if isinstance(logger, WandbLogger)]
    for logger in wandb_loggers:
        logger.log_image(key=key, images=[str(p) for p in paths], step=step, caption=[Path(p).stem for p in paths])
    return len(wandb_loggers)
