"""train.py and eval.py through the real configs: composition, bad input, a tiny end-to-end run."""

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from cli import ROOT, TINY_REACHER, run_script



def _compose(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="train", overrides=overrides)




def test_overrides_reach_the_config():
    cfg = _compose(["data.videos_per_task=4", "trainer.max_steps=30", "paths.data_dir=/some/dir",
                    "paths.output_dir=/other/dir"])
    assert cfg.data.videos_per_task == 4
    assert cfg.trainer.max_steps == 30
    assert cfg.data.data_dir == "/some/dir"
    assert cfg.paths.output_dir == "/other/dir"
    # the classifier switches the data to single-snippet batches
    assert cfg.model._target_.endswith("ClassifierLocalizer") and cfg.data.train_sampling == "snippets"


def test_meta_model_keeps_episodes():
    cfg = _compose(["model=maml_cnn3d"])
    assert cfg.data.train_sampling == "episodes"
    assert cfg.model.algorithm == "maml"


@pytest.mark.parametrize("override", ["model=no_such_model", "data.no_such_key=1"])
def test_unknown_group_or_key_fails_in_hydra(override):
    with pytest.raises(ConfigCompositionException):
        _compose([override])


@pytest.mark.parametrize("overrides, message", [
    (["data.videos_per_task=-2"], "error: data.videos_per_task: expected null or an integer >= 2, got -2"),
    # refused by the LightningModule's constructor, which Hydra instantiates
    (["model=maml_cnn3d", "model.inner_params=neck"], "error: model.inner_params must be one of"),
    (["model=classifier", "model.lr=-1"], "error: model.lr must be > 0"),
    # would otherwise test fresh weights and ignore the checkpoint
    (["train=false", "ckpt_path=/some/run/last.ckpt"], "error: train=false with ckpt_path=/some/run/last.ckpt"),
])
def test_impossible_value_fails_before_any_work(overrides, message, tmp_path):
    proc = run_script("train.py", overrides + [f"paths.data_dir={tmp_path}/data", f"paths.output_dir={tmp_path}/out"], tmp_path)
    assert proc.returncode != 0
    # one plain line naming the setting, not Hydra's traceback
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "data").exists() or not any((tmp_path / "data").iterdir())


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    out = tmp / "out"
    proc = run_script("train.py", TINY_REACHER + [f"paths.data_dir={tmp}/data", f"paths.output_dir={out}"], tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp, out


def test_classifier_end_to_end_writes_metrics(trained_run):
    _, out = trained_run
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ["test/miou_same_task", "test/miou_unseen_task", "test/acc_same_task", "test/acc_unseen_task"]:
        assert 0.0 <= metrics[key] <= 1.0, key
    assert (out / "config.yaml").is_file()
    assert (out / "checkpoints" / "last.ckpt").is_file()
    checkpoint = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert checkpoint["lfo_datamodule_class"] == "lfo.data.reacher_datamodule.ReacherDataModule"  # for eval.py's check


def test_best_checkpoint_is_kept_under_a_fixed_name(trained_run):
    _, out = trained_run
    last = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    tracked = next(v for k, v in last["callbacks"].items() if k.startswith("ModelCheckpoint"))["best_model_path"]
    assert tracked and Path(tracked).name.startswith("step_")  # the run validated: best is one of its saves
    best = torch.load(out / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    expected = torch.load(tracked, map_location="cpu", weights_only=True)
    assert best["global_step"] == expected["global_step"]
    for key, value in expected["state_dict"].items():
        assert torch.equal(best["state_dict"][key], value), key
    assert not list((out / "checkpoints").glob(".*.tmp"))


def test_eval_on_the_trained_checkpoint(trained_run):
    tmp, out = trained_run
    eval_out = tmp / "eval"
    proc = run_script("eval.py", [f"ckpt_path={out}/checkpoints/last.ckpt", "data.videos_per_task=3",
                            "+data.dataset_overrides.unseen_videos_per_task=3", "trainer.limit_test_batches=2",
                            f"paths.data_dir={tmp}/data", f"paths.output_dir={eval_out}"], tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((eval_out / "metrics.json").read_text())
    assert 0.0 <= metrics["test/miou_same_task"] <= 1.0


def test_eval_overrides_settings_of_the_checkpoint_module(trained_run):
    tmp, out = trained_run
    eval_out = tmp / "eval_argmax"
    proc = run_script("eval.py", [f"ckpt_path={out}/checkpoints/last.ckpt", "data.videos_per_task=3",
                            "+data.dataset_overrides.unseen_videos_per_task=3", "trainer.limit_test_batches=2",
                            "+model_overrides.decoding=argmax",
                            f"paths.data_dir={tmp}/data", f"paths.output_dir={eval_out}"], tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((eval_out / "metrics.json").read_text())
    # "smoothed" with argmax decoding is the raw prediction
    for row in ("same_task", "unseen_task"):
        assert metrics[f"test/miou_smoothed_{row}"] == metrics[f"test/miou_{row}"]


def test_eval_on_the_validation_split_touches_no_test_set(trained_run):
    tmp, out = trained_run
    eval_out = tmp / "eval_val"
    args = [f"ckpt_path={out}/checkpoints/last.ckpt", "data.videos_per_task=3",
            "+data.dataset_overrides.unseen_videos_per_task=3", f"paths.data_dir={tmp}/data"]
    proc = run_script("eval.py", args + ["split=val", f"paths.output_dir={eval_out}"], tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((eval_out / "metrics.json").read_text())
    assert 0.0 <= metrics["val/miou"] <= 1.0 and "val/miou_smoothed" in metrics
    assert not any(key.startswith("test/") for key in metrics)
    bad = run_script("eval.py", args + ["split=train", f"paths.output_dir={tmp / 'eval_bad'}"], tmp)
    assert bad.returncode != 0 and "split: expected 'test'" in bad.stderr and "'train'" in bad.stderr
    # another seed would hold out other videos, some of them trained on: refused, and said why
    other_seed = run_script("eval.py", args + ["seed=5", f"paths.output_dir={tmp / 'eval_seed'}"], tmp)
    assert other_seed.returncode != 0 and "data.split_seed: 0 in training, 5 here" in other_seed.stderr
    assert "Traceback" not in other_seed.stderr and not (tmp / "eval_seed" / "metrics.json").exists()
