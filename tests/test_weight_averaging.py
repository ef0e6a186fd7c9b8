"""callbacks=weight_averaging: an exponential moving average of a localizer's weights, through a real
Trainer (the net built at setup, as every localizer builds it), validated, checkpointed and resumed."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from lightning.pytorch.callbacks import ModelCheckpoint

from lfo import runs
from lfo.callbacks import checkpointing
from lfo.callbacks.weight_averaging import NetWeightAveraging
from lfo.models.meta_localizer_module import MetaLocalizer
from test_meta_localizer_module import CONFIGS, GRU_SPEC, EpisodeDataModule, feature_sequences

DECAY = 0.5


class WeightProbe(L.Callback):
    """Listed after the average: the weights training starts from, the raw weights after each step,
    the weights each validation and the test see."""

    def __init__(self):
        self.start, self.raw, self.validated, self.tested = None, [], [], None

    @staticmethod
    def _weights(pl_module):
        return {k: v.detach().clone() for k, v in pl_module.net.state_dict().items()}

    def on_train_start(self, trainer, pl_module):
        self.start = self._weights(pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.raw.append(self._weights(pl_module))

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        if batch_idx == 0:
            self.validated.append(self._weights(pl_module))

    def on_test_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        self.tested = self._weights(pl_module)


def _ema(history: list[dict]) -> dict:
    """torch's EMA: the first update copies, then average = decay * average + (1 - decay) * weights."""
    average = {k: v.clone() for k, v in history[0].items()}
    for weights in history[1:]:
        for k in average:
            average[k] = DECAY * average[k] + (1 - DECAY) * weights[k]
    return average


def _fit(tmp_path, max_steps, ckpt_path=None):
    torch.manual_seed(0)
    # n_way null: the head is built at setup from the datamodule, after the callbacks' setup
    model = MetaLocalizer(net={**GRU_SPEC, "n_way": None}, inner_lr=0.1, inner_steps=1, lr=0.05)
    probe = WeightProbe()
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        val_check_interval=1,
        num_sanity_val_steps=0,
        limit_val_batches=1,
        limit_test_batches=1,
        inference_mode=False,
        logger=False,
        callbacks=[NetWeightAveraging(decay=DECAY), probe, ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)],
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    data = EpisodeDataModule(feature_sequences(), episodes_per_epoch=8)
    trainer.fit(model, datamodule=data, ckpt_path=ckpt_path)
    # as lfo.training tests a fit: the saved checkpoint, by the same trainer
    trainer.test(model, datamodule=data, ckpt_path=tmp_path / "ckpt" / "last.ckpt", weights_only=True)
    return model, probe, torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)


def _net(state: dict) -> dict:
    return {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}


def _assert_close(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k)


def test_validation_and_checkpoints_get_the_average_and_training_the_raw_weights(tmp_path):
    model, probe, checkpoint = _fit(tmp_path, max_steps=3)
    assert len(probe.raw) == 3 and len(probe.validated) == 3
    for step in range(3):
        _assert_close(probe.validated[step], _ema(probe.raw[: step + 1]))
    assert not torch.allclose(probe.raw[-1]["head.weight"], probe.validated[-1]["head.weight"])
    # the checkpoint's weights are the average; the raw ones are kept for resuming
    _assert_close(_net(checkpoint["state_dict"]), _ema(probe.raw))
    _assert_close(_net(checkpoint["current_model_state"]), probe.raw[-1])
    assert int(checkpoint["averaging_state"]["n_averaged"]) == 3
    # the fitted module ends on the average, a test on the checkpoint by the same trainer runs on
    # it, and so does one on the checkpoint loaded alone
    _assert_close(probe.tested, _ema(probe.raw))
    _assert_close(_net(model.state_dict()), _ema(probe.raw))
    loaded = MetaLocalizer.load_from_checkpoint(tmp_path / "ckpt" / "last.ckpt", weights_only=True)
    _assert_close(_net(loaded.state_dict()), _ema(probe.raw))


def test_resuming_trains_on_from_the_raw_weights_and_the_average(tmp_path):
    _, first, _ = _fit(tmp_path / "first", max_steps=2)
    _, resumed, checkpoint = _fit(tmp_path / "first", max_steps=3, ckpt_path=tmp_path / "first" / "ckpt" / "last.ckpt")
    assert len(resumed.raw) == 1
    assert int(checkpoint["averaging_state"]["n_averaged"]) == 3
    _assert_close(_net(checkpoint["state_dict"]), _ema(first.raw + resumed.raw))
    # training went on from the raw weights, not from the average
    _assert_close(resumed.start, first.raw[-1])
    assert not torch.allclose(resumed.start["head.weight"], _ema(first.raw)["head.weight"])


@pytest.mark.parametrize("decay", [-0.1, 1.0])
def test_decay_outside_its_range_names_the_key(decay):
    with pytest.raises(ValueError, match="callbacks.weight_averaging.decay"):
        NetWeightAveraging(decay=decay)


def test_the_callbacks_config_adds_the_average_to_the_default_callbacks(tmp_path):
    overrides = ["callbacks=[default,weight_averaging]", "callbacks.progress_bar=null", f"paths.output_dir={tmp_path}"]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    kinds = [type(c) for c in runs.instantiate_group(cfg.callbacks)]
    assert kinds == [checkpointing.ModelCheckpoint, NetWeightAveraging]
