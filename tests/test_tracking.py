"""Experiment tracking: wandb offline (no network), results tables, and a Hydra multirun in which
every job saves its config and finishes its own wandb run."""

import csv
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from cli import ROOT, run_script
from lfo.callbacks.results_table import SET_COLUMNS, TASK_COLUMNS, ResultsTable



def test_wandb_logger_config_is_offline_and_under_the_run_dir():
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["logger=wandb", "paths.output_dir=/some/run"])
    assert cfg.logger.wandb._target_ == "lightning.pytorch.loggers.WandbLogger"
    assert cfg.logger.wandb.offline is True
    assert cfg.logger.wandb.save_dir == "/some/run"
    assert cfg.logger.wandb.log_model is False


class _Module:
    """The slice of MetaLocalizer the table reads: test_predictions and label()."""

    def __init__(self, predictions):
        self.test_predictions = predictions

    def label(self, probs, smoothed=False):
        # smoothed: a decoding that labels every snippet 0, so the two columns differ
        return torch.zeros(len(probs), dtype=torch.long) if smoothed else probs.argmax(dim=-1)


def _trainer(metrics, names=("same_task",)):
    return SimpleNamespace(
        callback_metrics={k: torch.tensor(v) for k, v in metrics.items()},
        datamodule=SimpleNamespace(test_set_names=list(names)),
        loggers=[], world_size=1, is_global_zero=True,
    )


def test_results_table_rows_per_set_and_per_task(tmp_path):
    right = (np.array([[0.9, 0.1], [0.2, 0.8]]), np.array([0, 1]))  # both snippets right
    wrong = (np.array([[0.1, 0.9], [0.8, 0.2]]), np.array([0, 1]))  # both wrong
    module = _Module({"same_task": [right, wrong, right]})
    trainer = _trainer({"test/miou_same_task": 0.5, "test/miou_same_task_std": 0.1,
                        "test/acc_same_task": 0.6, "test/acc_same_task_std": 0.2})
    table = ResultsTable(tmp_path)
    table.on_test_epoch_start(trainer, module)
    # two batches: tasks 7, 3 then 7 (the order test_step appends its predictions)
    table.on_test_batch_end(trainer, module, None, {"task_id": torch.tensor([7, 3])}, 0)
    table.on_test_batch_end(trainer, module, None, {"task_id": torch.tensor([7])}, 1)
    table.on_test_end(trainer, module)

    with open(tmp_path / "test_per_task.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == TASK_COLUMNS
    per_task = {int(r[1]): (int(r[2]), float(r[3]), float(r[4]), float(r[5])) for r in rows[1:]}
    # smoothed [0, 0] against [0, 1]: IoU 1/2 for label 0, 0 for label 1
    assert per_task == {3: (1, 0.0, 0.0, 0.25), 7: (2, 1.0, 1.0, 0.25)}
    with open(tmp_path / "test_sets.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == SET_COLUMNS
    assert rows[1][0] == "same_task" and [float(v) for v in rows[1][1:]] == pytest.approx([0.5, 0.1, 0.6, 0.2])


def test_results_table_without_predictions_writes_only_the_sets(tmp_path):
    trainer = _trainer({"test/miou_same_task": 0.5})
    table = ResultsTable(tmp_path)
    table.on_test_epoch_start(trainer, object())
    table.on_test_end(trainer, object())
    assert (tmp_path / "test_sets.csv").is_file()
    assert not (tmp_path / "test_per_task.csv").exists()


@pytest.mark.slow
def test_multirun_over_seeds_finishes_one_offline_wandb_run_per_job(tmp_path):
    sweep = tmp_path / "multirun"
    overrides = [
        "-m", "seed=0,1", "logger=many",
        "model=reptile_cnn3d", "model.inner_steps=1", "model.eval_inner_steps=1",
        "debug=fast", "data.videos_per_task=3", "+data.dataset_overrides.unseen_videos_per_task=3",
        "data.meta_batch_size=2", "data.eval_batch_size=2", "callbacks.progress_bar=null",
        "trainer.max_steps=1", "trainer.val_check_interval=1", "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=1", f"paths.data_dir={tmp_path}/data", f"hydra.sweep.dir={sweep}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    proc = run_script("train.py", overrides, tmp_path, timeout=1200, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_ids = set()
    for job, seed in [("0", 0), ("1", 1)]:
        out = sweep / job
        # the resolved config is saved with each job (and printed: "seed: <n>" on stdout)
        assert f"seed: {seed}" in (out / "config.yaml").read_text()
        metrics = json.loads((out / "metrics.json").read_text())
        assert 0.0 <= metrics["test/miou_same_task"] <= 1.0
        assert (out / "results/test_per_task.csv").is_file()
        (run_dir,) = (out / "wandb").glob("offline-run-*")
        run_id = run_dir.name.rsplit("-", 1)[-1]
        run_ids.add(run_id)
        # wandb's own log of this run: it was finished (by lfo.training, not left to exit)
        log = (run_dir / "logs/debug.log").read_text()
        assert f"finishing run lfo/{run_id}" in log
        assert f"'seed': {seed}," in log  # the resolved config went in as the run's config
        # offline records (protobuf) name the logged metrics
        records = (run_dir / f"run-{run_id}.wandb").read_bytes()
        assert b"val/miou" in records and b"train/loss" in records
        (per_task,) = (run_dir / "files/media/table/test").glob("per_task_*.table.json")
        table = json.loads(per_task.read_text())
        assert table["columns"] == TASK_COLUMNS and {row[0] for row in table["data"]} == {"same_task", "unseen_task"}
        assert list((run_dir / "files/media/table/test").glob("sets_*.table.json"))
    assert len(run_ids) == 2
    assert proc.stdout.count("task_name: train") >= 2
