"""The training and evaluation runs behind ``train.py`` and ``eval.py``.

Data flow: a composed config -> data (LightningDataModule) + model (LightningModule)
-> lightning.Trainer.fit -> Trainer.test -> ``${paths.output_dir}/metrics.json``.
Kept as functions so the demo and the paper's table experiments run the very same path.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from omegaconf import DictConfig, OmegaConf

from lfo import runs
from lfo.errors import LfoInputError
from lfo.callbacks.results_table import ResultsTable


def _finish_wandb(loggers) -> None:
    # every job of a Hydra multirun must close its own wandb run
    for logger in loggers:
        if type(logger).__name__ == "WandbLogger":
            logger.experiment.finish()


def _start_run(cfg: DictConfig) -> None:
    """Print and save the resolved config, then seed everything (workers included)."""
    if cfg.get("print_config", True):
        print(OmegaConf.to_yaml(cfg, resolve=True))
    runs.save_resolved_config(cfg, cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)


def train(cfg: DictConfig) -> dict[str, float]:
    if not cfg.get("train") and cfg.get("ckpt_path"):
        # ckpt_path resumes a fit; without one, trainer.test would test fresh weights
        raise LfoInputError(f"train=false with ckpt_path={cfg.ckpt_path}: train.py's ckpt_path resumes training; "
                            f"to test a checkpoint, run python eval.py ckpt_path={cfg.ckpt_path}")
    _start_run(cfg)

    datamodule: L.LightningDataModule = runs.instantiate(cfg.data)
    model: L.LightningModule = runs.instantiate(cfg.model)
    if cfg.get("train") and cfg.model.get("init_from") and not cfg.get("ckpt_path"):
        runs.warn_if_init_data_differ(cfg.model.init_from, datamodule)
    # always on: the module class in every checkpoint; test tables as CSV (and wandb.Table)
    results_table = ResultsTable(Path(cfg.paths.output_dir) / "results")
    callbacks = runs.instantiate_group(cfg.get("callbacks")) + [runs.RecordModuleClass(), results_table]
    loggers = runs.instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = runs.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    if cfg.get("train") and cfg.get("ckpt_path"):
        runs.keep_csv_history(loggers, resume_step=runs.checkpoint_step(cfg.ckpt_path))
    for logger in loggers:
        logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))

    metrics: dict = {}
    try:
        if cfg.get("train"):
            trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
            metrics.update(trainer.callback_metrics)
            # ModelCheckpoint's last.ckpt is only refreshed at validation; make it the final state,
            # which later runs start from (model.init_from=.../last.ckpt)
            last = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
            trainer.save_checkpoint(last)
            # what test uses, under a name later columns can give before the run (data.localizer_ckpt=.../best.ckpt)
            runs.keep_best_checkpoint(trainer, last.with_name("best.ckpt"), final=last)
        if cfg.get("test"):
            trainer.test(model, datamodule=datamodule, ckpt_path=runs.best_checkpoint(trainer), weights_only=True)
            metrics.update(trainer.callback_metrics)
    finally:
        _finish_wandb(loggers)
    path = runs.write_metrics(metrics, cfg.paths.output_dir)
    print(f"metrics written to {path}")
    return runs.scalar_metrics(metrics)


def evaluate(cfg: DictConfig) -> dict[str, float]:
    split = cfg.get("split", "test")
    if split not in ("test", "val"):
        raise LfoInputError(f"split: expected 'test' (the evaluation protocol) or 'val' (the validation episodes, "
                            f"for choosing settings such as model_overrides), got {split!r}")
    _start_run(cfg)

    datamodule: L.LightningDataModule = runs.instantiate(cfg.data)
    runs.check_evaluation_data(cfg.ckpt_path, datamodule)
    overrides = cfg.get("model_overrides")
    model = runs.load_module(cfg.ckpt_path, **(OmegaConf.to_container(overrides, resolve=True) if overrides else {}))
    loggers = runs.instantiate_group(cfg.get("logger"))
    results_table = ResultsTable(Path(cfg.paths.output_dir) / "results")
    trainer: L.Trainer = runs.instantiate(cfg.trainer, callbacks=[results_table], logger=loggers or False)
    try:
        (trainer.test if split == "test" else trainer.validate)(model, datamodule=datamodule)
    finally:
        _finish_wandb(loggers)
    path = runs.write_metrics(dict(trainer.callback_metrics), cfg.paths.output_dir)
    print(f"metrics written to {path}")
    return runs.scalar_metrics(trainer.callback_metrics)
