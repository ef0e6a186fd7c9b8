"""Segmentation "barcode" plots of a few fixed validation episodes, after every validation.

For the first ``n_episodes`` episodes of validation dataloader 0 the callback asks the localizer
itself for the target's labels, through the module's public one-shot interface
(docs/architecture.md, "Localizer interface"):

    probs = pl_module.localize(support_x, support_y, query_x)   # (Nq, K), adapts on the demo
    labels = pl_module.label(probs)                             # (Nq,), -1 = none of the above

so the module needs no bookkeeping for plots, and the strips show exactly what the validation
metrics score (adaptation is deterministic full-batch SGD). The DataModule's validation episodes
are fixed, so the same episodes are drawn at every validation and the strips show the prediction
improving over training.

PNGs go to ``dirpath`` (``${paths.output_dir}/plots``); when a WandbLogger is attached the same
images are logged under ``image_key``. Only global rank 0 draws (and re-localizes).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn

from lfo import plots


class SegmentationPlots(L.Callback):
    def __init__(self, dirpath: str, n_episodes: int = 4, every_n_validations: int = 1, image_key: str = "val/barcodes"):
        if n_episodes < 1:
            raise ValueError(f"segmentation_plots.n_episodes must be >= 1, got {n_episodes}")
        if every_n_validations < 1:
            raise ValueError(f"segmentation_plots.every_n_validations must be >= 1, got {every_n_validations}")
        self.dirpath = Path(dirpath)
        self.n_episodes = n_episodes
        self.every_n_validations = every_n_validations
        self.image_key = image_key
        self._validations_seen = 0
        self._episodes: list[dict] = []
        self._active = False

    # kept in checkpoints, so that a resumed run keeps plotting every n-th validation on schedule
    def state_dict(self) -> dict:
        return {"validations_seen": self._validations_seen}

    def load_state_dict(self, state_dict: dict) -> None:
        self._validations_seen = int(state_dict.get("validations_seen", 0))

    def on_validation_epoch_start(self, trainer, pl_module):
        self._episodes = []
        self._active = False
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        self._validations_seen += 1
        if (self._validations_seen - 1) % self.every_n_validations:
            return
        if not (callable(getattr(pl_module, "localize", None)) and callable(getattr(pl_module, "label", None))):
            rank_zero_warn(
                f"SegmentationPlots: {type(pl_module).__name__} has no localize()/label(); no barcode plots are written"
            )
            return
        self._active = True

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        if not self._active or dataloader_idx != 0 or len(self._episodes) >= self.n_episodes:
            return
        for i in range(batch["support_x"].shape[0]):
            if len(self._episodes) >= self.n_episodes:
                break
            support_mask, query_mask = batch["support_mask"][i], batch["query_mask"][i]
            support_y = batch["support_y"][i][support_mask]
            probs = pl_module.localize(batch["support_x"][i][support_mask], support_y, batch["query_x"][i][query_mask],
                                       n_way=int(batch["n_way"]))
            with torch.no_grad():
                prediction = pl_module.label(probs)
            self._episodes.append({
                "support_y": support_y.cpu().numpy(),
                "query_y": batch["query_y"][i][query_mask].cpu().numpy(),
                "query_pred": torch.as_tensor(prediction).cpu().numpy(),
                "task_id": int(batch["task_id"][i]),
                "n_way": int(batch["n_way"]),
            })

    def on_validation_epoch_end(self, trainer, pl_module):
        if not self._active or not self._episodes:
            return
        paths = self.write_barcodes(self._episodes, trainer.global_step)
        plots.log_images(trainer.loggers, self.image_key, paths, step=trainer.global_step)
        self._episodes = []

    def write_barcodes(self, episodes: list[dict], step: int) -> list[Path]:
        paths = []
        for index, episode in enumerate(episodes):
            figure = plots.barcode_figure(
                episode["support_y"], episode["query_y"], episode["query_pred"],
                label_names=[f"demo step {k}" for k in range(episode["n_way"])],
                title=f"validation episode {index} (task {episode['task_id']}), step {step}",
            )
            paths.append(plots.save_figure(figure, self.dirpath / f"val_barcode_ep{index}_step{step:06d}.png"))
        return paths
