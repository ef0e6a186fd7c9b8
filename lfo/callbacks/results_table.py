"""Tables of test results: one row per test set, and one per (test set, task) where the module
keeps its test predictions (``MetaLocalizer.test_predictions``).

Written at the end of every test to ``dirpath`` as ``test_sets.csv`` and ``test_per_task.csv``;
when a WandbLogger is attached, also logged as ``wandb.Table`` under ``test/sets`` and
``test/per_task``. Per-task mIoU is the mean over the task's pairs (all repeats pooled), with
the labels ``module.label(probs)`` that the test metrics score (``miou_smoothed``: those of
``module.label(probs, smoothed=True)``, the decoding in use).

Where the module made choices on validation or swept the "none" threshold (``MetaLocalizer``),
also ``none_threshold_sweep.csv`` (one row per episode set and threshold: ``validation`` = the
episodes ``model.none_threshold=auto`` chose from, then each test set with -1 ground truth;
``chosen`` marks the threshold in use) and ``viterbi_penalty.csv`` (validation smoothed mIoU per
switch penalty, ``chosen`` marking the one in use).
"""

from __future__ import annotations

import csv
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import WandbLogger

from lfo.metrics import pair_metrics
from lfo.runs import atomic_file, from_every_process, loader_name

SET_COLUMNS = ["test_set", "miou", "miou_std", "acc", "acc_std"]
TASK_COLUMNS = ["test_set", "task_id", "pairs", "miou", "acc", "miou_smoothed"]
SWEEP_COLUMNS = ["episodes", "threshold", "none_precision", "none_recall", "none_f1", "miou", "acc", "chosen"]
PENALTY_COLUMNS = ["switch_penalty", "val_miou_smoothed", "chosen"]


def _write_csv(path: Path, columns: list[str], rows: list[list]) -> None:
    with atomic_file(path) as temporary, open(temporary, "w", newline="") as f:  # never half a table
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows(rows)


class ResultsTable(L.Callback):
    def __init__(self, dirpath: str | Path = "results"):
        self.dirpath = Path(dirpath)
        self._task_ids: dict[str, list[int]] = {}

    def _set_names(self, trainer) -> list[str]:
        names = getattr(trainer.datamodule, "test_set_names", None) if trainer.datamodule else None
        return list(names) if names else [""]

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        self._task_ids = {}

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not isinstance(batch, dict) or "task_id" not in batch:
            return  # not localization episodes (e.g. the reward model's frame pairs)
        # the task of each episode, in the order test_step appends to test_predictions
        name = loader_name(trainer, dataloader_idx, "test_set_names")
        self._task_ids.setdefault(name, []).extend(int(t) for t in batch["task_id"])

    def _set_rows(self, trainer) -> list[list]:
        metrics = trainer.callback_metrics
        rows = []
        for name in self._set_names(trainer):
            suffix = f"_{name}" if name else ""
            keys = [f"test/miou{suffix}", f"test/miou{suffix}_std", f"test/acc{suffix}", f"test/acc{suffix}_std"]
            values = [metrics.get(key) for key in keys]
            if values[0] is not None:
                rows.append([name] + [float(v) if v is not None else None for v in values])
        return rows

    def _task_rows(self, pl_module) -> list[list]:
        predictions = getattr(pl_module, "test_predictions", None) or {}
        rows = []
        for name, pairs in predictions.items():
            tasks = self._task_ids.get(name, [])
            if len(tasks) != len(pairs):
                continue  # predictions of another run; nothing reliable to attribute
            per_task: dict[int, list[tuple[float, float, float]]] = {}  # (miou, acc, miou_smoothed) per pair
            for task, (probs, target) in zip(tasks, pairs):
                probs = torch.from_numpy(probs)
                raw = pair_metrics(pl_module.label(probs).cpu().numpy(), target)
                smoothed = pair_metrics(pl_module.label(probs, smoothed=True).cpu().numpy(), target)
                per_task.setdefault(task, []).append((raw["miou"], raw["acc"], smoothed["miou"]))
            for task, records in sorted(per_task.items()):
                rows.append([name, task, len(records), *(float(v) for v in np.mean(records, axis=0))])
        return rows

    def _sweep_rows(self, pl_module) -> list[list]:
        chosen = getattr(pl_module, "none_threshold", None)
        rows = []
        for episodes, sweep in (getattr(pl_module, "none_sweeps", None) or {}).items():
            for r in sweep:
                values = [r[k] for k in SWEEP_COLUMNS[1:-1]]
                rows.append([episodes, *values, chosen is not None and r["threshold"] == chosen])
        return rows

    def _penalty_rows(self, pl_module) -> list[list]:
        chosen = getattr(pl_module, "chosen_switch_penalty", None)
        scores = getattr(pl_module, "penalty_scores", None) or []
        return [[r["switch_penalty"], r["miou_smoothed"], r["switch_penalty"] == chosen] for r in scores]

    def on_test_end(self, trainer, pl_module) -> None:
        # on_test_end: after the module's on_test_epoch_end has logged the protocol metrics
        set_rows = self._set_rows(trainer)
        task_rows = [row for part in from_every_process(trainer, self._task_rows(pl_module)) for row in part]
        if not trainer.is_global_zero:
            return
        _write_csv(self.dirpath / "test_sets.csv", SET_COLUMNS, set_rows)
        if task_rows:
            _write_csv(self.dirpath / "test_per_task.csv", TASK_COLUMNS, task_rows)
        # already pooled over the processes by the module
        sweep_rows, penalty_rows = self._sweep_rows(pl_module), self._penalty_rows(pl_module)
        if sweep_rows:
            _write_csv(self.dirpath / "none_threshold_sweep.csv", SWEEP_COLUMNS, sweep_rows)
        if penalty_rows:
            _write_csv(self.dirpath / "viterbi_penalty.csv", PENALTY_COLUMNS, penalty_rows)
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.log_table("test/sets", columns=SET_COLUMNS, data=set_rows)
                if task_rows:
                    logger.log_table("test/per_task", columns=TASK_COLUMNS, data=task_rows)
