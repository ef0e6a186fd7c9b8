"""The run plumbing: atomic files, metrics.json, and the module class recorded in checkpoints."""

import json
import os

import lightning as L
import pytest
import torch

from lfo import runs
from lfo.errors import LfoInputError


class _TinyModule(L.LightningModule):
    def __init__(self, width: int = 3):
        super().__init__()
        if width < 1:
            raise LfoInputError(f"model.width must be >= 1, got {width}")
        self.save_hyperparameters()
        self.layer = torch.nn.Linear(width, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


class _OtherModule(_TinyModule):
    pass


def _fit(tmp_path, module):
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(8, 3)), batch_size=4)
    trainer = L.Trainer(
        max_steps=2, logger=False, enable_progress_bar=False, default_root_dir=tmp_path,
        callbacks=[runs.RecordModuleClass()], enable_model_summary=False,
    )
    trainer.fit(module, data)
    path = tmp_path / "tiny.ckpt"
    trainer.save_checkpoint(path)
    return path


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    runs.atomic_write_text(target, "old")
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # readable as open() makes files, not owner-only

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(runs.os, "replace", broken_replace)
    with pytest.raises(OSError):
        runs.atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_metrics_json_is_flat_floats(tmp_path):
    path = runs.write_metrics(
        {"test/miou": torch.tensor(0.5), "val/acc": 1, "curve": torch.zeros(3), "name": "x", "bad": float("nan")},
        tmp_path,
    )
    assert json.loads(path.read_text()) == {"bad": None, "test/miou": 0.5, "val/acc": 1.0}


def test_checkpoint_records_module_class_and_loads_weights_only(tmp_path):
    module = _TinyModule(width=3)
    path = _fit(tmp_path, module)
    loaded = runs.load_module(path)
    assert type(loaded) is _TinyModule
    assert torch.equal(loaded.layer.weight, module.layer.weight)


def test_wrong_kind_of_checkpoint_is_refused(tmp_path):
    path = _fit(tmp_path, _TinyModule())
    with pytest.raises(LfoInputError, match=r"ckpt_path=.*: a _TinyModule checkpoint, expected _OtherModule"):
        runs.load_module(path, expected=_OtherModule)


def test_a_misspelt_override_is_an_error_not_ignored(tmp_path):
    path = _fit(tmp_path, _TinyModule(width=3))
    assert runs.load_module(path, width=3).hparams.width == 3
    with pytest.raises(LfoInputError, match=r"model_overrides.widht: _TinyModule .* no such setting; its settings: \['width'\]"):
        runs.load_module(path, widht=3)
    # a value the module refuses names the checkpoint it was loaded from
    with pytest.raises(LfoInputError, match=r"^ckpt_path=.*\.ckpt: model.width must be >= 1, got 0$"):
        runs.load_module(path, width=0)


def test_unreadable_checkpoints_are_input_errors_naming_the_setting(tmp_path):
    path = _fit(tmp_path, _TinyModule())
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(LfoInputError, match=r"ckpt_path=.*truncated.ckpt: not a readable PyTorch checkpoint"):
        runs.load_module(truncated)
    with pytest.raises(LfoInputError, match=r"ckpt_path=.*gone.ckpt: no such checkpoint file"):
        runs.load_module(tmp_path / "gone.ckpt")
    # a plain state_dict given to resume from: its weights only fit model.init_from
    weights = tmp_path / "weights.pt"
    torch.save(_TinyModule().state_dict(), weights)
    with pytest.raises(LfoInputError, match=r"ckpt_path=.*weights.pt: no 'global_step'.*model.init_from="):
        runs.checkpoint_step(weights)
    assert runs.checkpoint_step(path) == 2 and runs.checkpoint_step("last") is None


def test_foreign_checkpoint_names_the_missing_key(tmp_path):
    path = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, path)
    with pytest.raises(ValueError, match="lfo_module_class"):
        runs.load_module(path)


class _ValidatedModule(_TinyModule):
    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self.layer(batch[0]).pow(2).mean())


@pytest.mark.parametrize(("monitor", "tests_a_checkpoint"), [(None, False), ("val/loss", True)])
def test_the_final_weights_are_tested_when_no_key_is_monitored(tmp_path, monitor, tests_a_checkpoint):
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(8, 3)), batch_size=4)
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path, monitor=monitor, save_last=True)
    # validation (and so a checkpoint save) at step 2 of 3: the end of the fit is newer than any save
    trainer = L.Trainer(
        max_steps=3, val_check_interval=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[checkpoint], default_root_dir=tmp_path,
    )
    trainer.fit(_ValidatedModule(), data, data)
    assert checkpoint.best_model_path  # ModelCheckpoint names a "best" either way
    chosen = runs.best_checkpoint(trainer)
    assert (chosen == checkpoint.best_model_path) if tests_a_checkpoint else chosen is None


def _classifier(init_from=None):
    from lfo.models.classifier_module import ClassifierLocalizer
    return ClassifierLocalizer({"name": "cnn3d", "n_way": 2}, init_from=init_from)


def _meta_localizer(init_from=None):
    from lfo.models.meta_localizer_module import MetaLocalizer
    return MetaLocalizer({"name": "cnn3d", "n_way": 2}, init_from=init_from)


def _reward(init_from=None):
    from lfo.models.reward_module import RewardPairwiseModule
    return RewardPairwiseModule(n_subtasks=2, init_from=init_from)


@pytest.mark.parametrize("build", [_classifier, _meta_localizer, _reward])
def test_a_fine_tuned_checkpoint_loads_without_its_init_from_file(tmp_path, build):
    source = tmp_path / "source.ckpt"
    torch.save({"state_dict": build().state_dict()}, source)
    module = build(init_from=str(source))
    trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)
    trainer.strategy.connect(module)
    path = tmp_path / "tuned.ckpt"
    trainer.save_checkpoint(path)
    source.unlink()  # gone, or replaced: the checkpoint holds the weights
    loaded = type(module).load_from_checkpoint(path, weights_only=True)
    assert loaded.hparams.init_from is None
    assert torch.load(path, weights_only=True)["lfo_initialized_from"] == str(source)
    for key, value in module.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    # a checkpoint saved before forget_init_from still names the file: runs.load_module does not read it
    old_style = torch.load(path, weights_only=True)
    old_style["hyper_parameters"]["init_from"] = str(source)
    old_style[runs.MODULE_CLASS_KEY] = f"{type(module).__module__}.{type(module).__qualname__}"
    torch.save(old_style, tmp_path / "old.ckpt")
    reloaded = runs.load_module(tmp_path / "old.ckpt").state_dict()
    for key, value in module.state_dict().items():
        assert torch.equal(reloaded[key], value), key


def test_evaluation_data_must_split_as_the_checkpoints_training_did(tmp_path):
    from lfo.data.activitynet_datamodule import ActivityNetDataModule
    from lfo.data.reacher_datamodule import ReacherDataModule

    trained = ReacherDataModule(data_dir=str(tmp_path), preset="a", seed=2)
    path = tmp_path / "trained.ckpt"
    # as train.py stores them: Lightning the settings, RecordModuleClass the class
    torch.save({"datamodule_hyper_parameters": dict(trained.hparams),
                runs.DATAMODULE_CLASS_KEY: "lfo.data.reacher_datamodule.ReacherDataModule"}, path)
    # other paths, test budgets and spellings of the same videos may differ
    runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path / "elsewhere"), preset="A", seed=2,
                                                       videos_per_task=100, max_pairs_per_task=5,
                                                       dataset_overrides={"unseen_videos_per_task": 3}))
    with pytest.raises(LfoInputError, match=r"trained.ckpt: .*data.split_seed: 2 in training, 0 here.*split_seed=null follows seed="):
        runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), preset="a", seed=0))
    with pytest.raises(LfoInputError, match=r"the training videos .*'preset': 'A'.* in training, .*'preset': 'B'"):
        runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), preset="b", seed=2))
    with pytest.raises(LfoInputError, match=r"data.snippet_stride: 8 in training, 4 here"):
        runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), seed=2, snippet_stride=4))
    with pytest.raises(LfoInputError, match=r"data.drop_mixed_windows: True in training, False here"):
        runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), seed=2, drop_mixed_windows=False))
    # 0 would validate (and choose "auto" settings) on the same_task test videos; more, on training videos
    with pytest.raises(LfoInputError, match=r"data.val_videos_per_task: 4 in training, 0 here"):
        runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), seed=2, val_videos_per_task=0))
    # another kind of data: named by the class the checkpoint records, or failing to make this kind
    activitynet = ActivityNetDataModule(seed=2)
    torch.save({"datamodule_hyper_parameters": dict(activitynet.hparams),
                runs.DATAMODULE_CLASS_KEY: "lfo.data.activitynet_datamodule.ActivityNetDataModule"}, path)
    with pytest.raises(LfoInputError, match=r"trained on ActivityNetDataModule data, ReacherDataModule here"):
        runs.check_evaluation_data(path, trained)
    with pytest.raises(LfoInputError, match=r"data.split_seed: 0 in training, 1 here"):
        runs.check_evaluation_data(path, ActivityNetDataModule(seed=2, split_seed=1))
    # written before the class was recorded: the kind told by settings the datamodule does not have
    torch.save({"datamodule_hyper_parameters": dict(activitynet.hparams)}, path)
    with pytest.raises(LfoInputError, match=r"trained on other data than ReacherDataModule \(settings it does not have"):
        runs.check_evaluation_data(path, trained)
    # training-only settings are not validated again: only those the signature reads are rebuilt
    torch.save({"datamodule_hyper_parameters": {**dict(trained.hparams), "color_mix": -1.0}}, path)
    runs.check_evaluation_data(path, ReacherDataModule(data_dir=str(tmp_path), seed=2))
    torch.save({"state_dict": {}}, tmp_path / "bare.ckpt")
    runs.check_evaluation_data(tmp_path / "bare.ckpt", trained)  # no data settings stored: nothing to compare


def test_split_seed_keeps_a_checkpoints_split_and_init_from_warns_where_it_differs(tmp_path, caplog):
    from lfo.data.reacher_datamodule import ReacherDataModule

    trained = ReacherDataModule(data_dir=str(tmp_path), preset="a", seed=2)
    path = tmp_path / "trained.ckpt"
    settings = dict(trained.hparams)
    torch.save({"datamodule_hyper_parameters": settings,
                runs.DATAMODULE_CLASS_KEY: "lfo.data.reacher_datamodule.ReacherDataModule"}, path)
    kept = ReacherDataModule(data_dir=str(tmp_path), preset="a", seed=5, split_seed=2)
    runs.check_evaluation_data(path, kept)  # another seed, the same split
    with caplog.at_level("WARNING", logger="lfo.runs"):
        assert runs.warn_if_init_data_differ(path, kept) == []
    assert not caplog.records
    # written before data.split_seed: its split came from data.seed
    del settings["split_seed"]
    torch.save({"datamodule_hyper_parameters": settings,
                runs.DATAMODULE_CLASS_KEY: "lfo.data.reacher_datamodule.ReacherDataModule"}, path)
    runs.check_evaluation_data(path, kept)
    # a MAML seed from another seed's classifier: said (its same-task test may not be held out), not refused
    other = ReacherDataModule(data_dir=str(tmp_path), preset="a", seed=5)
    with caplog.at_level("WARNING", logger="lfo.runs"):
        assert runs.warn_if_init_data_differ(path, other) == ["data.split_seed: 2 in training, 5 here"]
    assert "model.init_from=" in caplog.text and "data.split_seed: 2 in training, 5 here" in caplog.text
    # weights of another kind of data share no videos: nothing to say
    caplog.clear()
    torch.save({"datamodule_hyper_parameters": {"n_way": 5},
                runs.DATAMODULE_CLASS_KEY: "lfo.data.activitynet_datamodule.ActivityNetDataModule"}, path)
    with caplog.at_level("WARNING", logger="lfo.runs"):
        assert runs.warn_if_init_data_differ(path, other) == []
    assert not caplog.records
