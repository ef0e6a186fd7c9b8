"""An exponential moving average of the weights, validated, checkpointed and tested in their place
(beyond the paper; ``"callbacks=[default,weight_averaging]"``).

Lightning's ``EMAWeightAveraging`` does the work: after every optimizer step it updates the
average; validation runs on the average, so ``val/miou`` picks the best *averaged* weights; a
checkpoint stores the average as its ``state_dict`` (what ``trainer.test``, ``eval.py`` and a later
``model.init_from`` load) and the raw weights under ``current_model_state`` (what ``ckpt_path=``
resumes training from). Training itself is unchanged: the optimizer steps the raw weights.
"""

from __future__ import annotations

import lightning as L
from lightning.pytorch.callbacks import EMAWeightAveraging
from lightning.pytorch.trainer.states import TrainerFn


class NetWeightAveraging(EMAWeightAveraging):
    """``EMAWeightAveraging`` for modules that build their net at ``setup``.

    Lightning calls the callbacks' ``setup`` before the module's, and the localizers size their head
    from the datamodule there (``lfo.models.checkpoints.NetFromSpec``): the average would be copied
    from a module without its net. So the module's ``setup`` runs first, and Lightning calls it
    again: it must be safe to run twice (every lfo module's is; ``NetFromSpec.setup`` returns at once).

    Lightning also hands a checkpoint to the callbacks when ``trainer.test(ckpt_path=...)`` loads one
    after the fit, and ``EMAWeightAveraging`` would then put the raw weights back in place of the
    average: only a fit (resuming) restores them here.
    """

    def __init__(self, decay: float = 0.99, update_starting_at_step: int | None = None):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"callbacks.weight_averaging.decay must lie in [0, 1), got {decay!r}")
        super().__init__(decay=decay, update_starting_at_step=update_starting_at_step)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit":
            pl_module.setup(stage)
        super().setup(trainer, pl_module, stage)

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        if trainer.state.fn == TrainerFn.FITTING:
            super().on_load_checkpoint(trainer, pl_module, checkpoint)
