"""Evaluate a trained checkpoint: ``python eval.py ckpt_path=<checkpoint> data=<data>``.

The module class is read from the checkpoint; the evaluation protocol (held-out pairs, at most
100 per task, 3 repeats, mean and std) is the DataModule's test set.
"""

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

from lfo import runs


@hydra.main(version_base="1.3", config_path="configs", config_name="eval")
def main(cfg: DictConfig) -> dict:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    runs.save_resolved_config(cfg, cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)

    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data)
    model = runs.load_module(cfg.ckpt_path)
    loggers = runs.instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, logger=loggers or False)
    trainer.test(model, datamodule=datamodule)
    path = runs.write_metrics(dict(trainer.callback_metrics), cfg.paths.output_dir)
    print(f"metrics written to {path}")
    return runs.scalar_metrics(trainer.callback_metrics)


if __name__ == "__main__":
    main()
