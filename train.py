"""Train one lfo model: ``python train.py model=<model> data=<data> [overrides]``.

Data flow: configs/train.yaml -> data (a LightningDataModule) + model (a LightningModule)
-> lightning.Trainer.fit -> Trainer.test -> ${paths.output_dir}/metrics.json.
"""

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

from lfo import runs


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig) -> dict:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    runs.save_resolved_config(cfg, cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)

    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data)
    model: L.LightningModule = hydra.utils.instantiate(cfg.model)
    callbacks = runs.instantiate_group(cfg.get("callbacks")) + [runs.RecordModuleClass()]
    loggers = runs.instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)

    metrics = {}
    try:
        if cfg.get("train"):
            trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
            metrics.update(trainer.callback_metrics)
        if cfg.get("test"):
            best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
            trainer.test(model, datamodule=datamodule, ckpt_path=best or None)
            metrics.update(trainer.callback_metrics)
    finally:
        for logger in loggers:
            # each job of a multirun must close its own wandb run
            if hasattr(logger, "experiment") and type(logger).__name__ == "WandbLogger":
                logger.experiment.finish()
    path = runs.write_metrics(metrics, cfg.paths.output_dir)
    print(f"metrics written to {path}")
    return runs.scalar_metrics(metrics)


if __name__ == "__main__":
    main()
