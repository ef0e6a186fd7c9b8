"""Checkpoints through the real CLI: resume (``ckpt_path=``) continues the very same run,
fine-tune (``model.init_from=``) loads weights only, and every localizer's checkpoint loads with
``weights_only=True``."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import hydra
import lightning
import pytest
import torch
from hydra import compose, initialize_config_dir

from lfo import runs
from lfo.data.episodes import EpochSampler
from lfo.data.reacher_datamodule import ReacherDataModule

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "debug=fast",
    "data.videos_per_task=3",
    "+data.dataset_overrides.unseen_videos_per_task=3",
    "callbacks.progress_bar=null",
    "+print_config=false",
    "trainer.limit_val_batches=1",
]
# Reptile, 2 episodes a step, 3 steps an epoch: stopping at step 2 interrupts an epoch
REPTILE = [
    "model=reptile_cnn3d",
    "model.inner_steps=1",
    "model.eval_inner_steps=1",
    "data.meta_batch_size=2",
    "data.episodes_per_epoch=6",
    "trainer.val_check_interval=2",
    "test=false",
]


def _train(overrides, tmp, out):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *TINY, f"paths.data_dir={tmp}/data", f"paths.output_dir={out}",
         *overrides],
        cwd=tmp, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def resumed_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("resume")
    _train(REPTILE + ["trainer.max_steps=4"], tmp, tmp / "whole")
    _train(REPTILE + ["trainer.max_steps=2"], tmp, tmp / "first_half")
    # what an interrupted run leaves: ModelCheckpoint's save at its last validation (step 2, inside
    # epoch 0). The first half's final last.ckpt is not that: a fit ended by max_steps counts its
    # epoch as finished, so resuming it starts a new epoch.
    interrupted = f"{tmp}/first_half/checkpoints/step_000002.ckpt"
    _train(REPTILE + ["trainer.max_steps=4", f"ckpt_path={interrupted}"], tmp, tmp / "resumed")
    return tmp


@pytest.mark.slow
def test_resume_reaches_the_same_step_weights_and_metrics(resumed_runs):
    whole = _load(resumed_runs / "whole/checkpoints/last.ckpt")
    half = _load(resumed_runs / "first_half/checkpoints/step_000002.ckpt")
    resumed = _load(resumed_runs / "resumed/checkpoints/last.ckpt")
    assert half["global_step"] == 2
    assert resumed["global_step"] == whole["global_step"] == 4
    assert resumed["epoch"] == whole["epoch"]
    for key, value in whole["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][key], value, rtol=1e-5, atol=1e-6, msg=key)
    # the optimizer state went on too (Adam's step count and moments)
    assert resumed["optimizer_states"][0]["state"][0]["step"] == whole["optimizer_states"][0]["state"][0]["step"]
    whole_metrics = json.loads((resumed_runs / "whole/metrics.json").read_text())
    resumed_metrics = json.loads((resumed_runs / "resumed/metrics.json").read_text())
    for key in ["train/loss", "val/miou", "val/query_loss"]:
        assert resumed_metrics[key] == pytest.approx(whole_metrics[key], rel=1e-5, abs=1e-6), key
    # and the second half moved the weights: the test could fail
    assert any(not torch.equal(half["state_dict"][k], v) for k, v in whole["state_dict"].items())


@pytest.mark.slow
def test_checkpoint_callback_keeps_last_and_best_on_a_logged_key(resumed_runs):
    checkpoints = resumed_runs / "whole/checkpoints"
    assert (checkpoints / "last.ckpt").is_file()
    best = [p for p in checkpoints.glob("step_*.ckpt")]
    assert len(best) == 1
    state = _load(checkpoints / "last.ckpt")
    callback_state = next(v for k, v in state["callbacks"].items() if k.startswith("ModelCheckpoint"))
    assert callback_state["monitor"] == "val/miou"
    assert Path(callback_state["best_model_path"]) == best[0]
    assert 0.0 <= float(callback_state["best_model_score"]) <= 1.0


@pytest.mark.slow
def test_finetune_loads_weights_only_without_the_head(resumed_runs):
    tmp = resumed_runs
    # a classifier checkpoint (head over the 4 training colours) starts a 2-way Reptile run
    _train(["model=classifier", "trainer.max_steps=2", "test=false"], tmp, tmp / "classifier")
    source = _load(tmp / "classifier/checkpoints/last.ckpt")
    # lr 0: one optimizer step leaves the weights as loaded
    proc = _train(
        REPTILE + ["trainer.max_steps=1", "model.lr=0.0", f"model.init_from={tmp}/classifier/checkpoints/last.ckpt"],
        tmp, tmp / "finetuned",
    )
    tuned = _load(tmp / "finetuned/checkpoints/last.ckpt")
    log = proc.stdout + proc.stderr
    assert "missing (left fresh): ['head.bias', 'head.weight']" in log
    assert "unexpected (ignored): none" in log
    backbone = [k for k in tuned["state_dict"] if ".backbone." in k or k.startswith("net.backbone.")]
    assert backbone
    for key in backbone:
        torch.testing.assert_close(tuned["state_dict"][key], source["state_dict"][key], msg=key)
    assert tuned["state_dict"]["net.head.weight"].shape != source["state_dict"]["net.head.weight"].shape
    # a fresh optimizer and fresh loops: one step, not the classifier's two plus one
    assert tuned["global_step"] == 1
    assert tuned["optimizer_states"][0]["state"][0]["step"] == 1
    # the weights are in the checkpoint: loading it needs no init_from file
    assert tuned["hyper_parameters"]["init_from"] is None
    module = runs.load_module(tmp / "finetuned/checkpoints/last.ckpt")
    assert module.hparams.init_from is None


@pytest.mark.slow
def test_cli_checkpoints_load_with_weights_only(resumed_runs):
    for run in ["whole", "classifier", "finetuned"]:
        path = resumed_runs / run / "checkpoints/last.ckpt"
        if not path.is_file():
            pytest.skip("the fine-tune test did not run")
        module = runs.load_module(path)
        assert module.net is not None and sum(p.numel() for p in module.parameters()) > 0


LOCALIZER_CONFIGS = ["classifier", "rnn_classifier", "maml_cnn3d", "reptile_cnn3d", "maml_gru", "reptile_gru"]


@pytest.mark.parametrize("model", LOCALIZER_CONFIGS)
def test_every_localizer_checkpoint_loads_with_weights_only(model, tmp_path):
    overrides = [f"model={model}", "model.net.n_way=3"]
    if "gru" in model or model == "rnn_classifier":
        overrides.append("data=activitynet_synthetic")
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides)
    module = hydra.utils.instantiate(cfg.model)
    # what Lightning writes: the state_dict and the hyper-parameters, plus our module-class entry
    path = tmp_path / "module.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__,
            runs.MODULE_CLASS_KEY: f"{type(module).__module__}.{type(module).__qualname__}",
        },
        path,
    )
    loaded = runs.load_module(path)  # weights_only=True inside
    assert type(loaded) is type(module)
    for key, value in module.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, msg=key)


@pytest.mark.parametrize(
    ("overrides", "monitor"),
    [
        (["model=maml_cnn3d"], "val/miou"),
        (["model=classifier"], "val/miou"),
        # the reward model logs no val/miou: its config sets checkpoint_monitor
        (["model=reward_pairwise", "data=reward_clips"], "val/pair_acc"),
    ],
)
def test_checkpoint_monitor_follows_the_model(overrides, monitor):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides + ["paths.output_dir=/out"])
    checkpoint = hydra.utils.instantiate(cfg.callbacks.model_checkpoint)
    assert checkpoint.monitor == monitor and checkpoint.mode == "max" and checkpoint.save_last


def test_resumed_epoch_sampler_continues_the_stream():
    sampler = EpochSampler(6, start=2)
    assert list(sampler) == [2, 3, 4, 5, 6, 7]  # n indices still: a DistributedSampler needs its length
    sampler.set_epoch(1)
    assert list(sampler) == list(range(6, 12))  # only the resumed epoch skips


@pytest.mark.parametrize(("completed", "world_size", "expected"), [(0, 1, 0), (1, 1, 2), (1, 2, 4), (3, 1, 0)])
def test_datamodule_skips_the_episodes_of_the_interrupted_epoch(completed, world_size, expected):
    datamodule = ReacherDataModule(meta_batch_size=2, episodes_per_epoch=6)
    assert datamodule._episodes_done_this_epoch() == 0  # no trainer attached
    progress = SimpleNamespace(current=SimpleNamespace(completed=completed))
    datamodule.trainer = SimpleNamespace(
        fit_loop=SimpleNamespace(epoch_loop=SimpleNamespace(batch_progress=progress)), world_size=world_size
    )
    # 3 batches of 2 make the epoch: a checkpoint after the last one resumes at the next epoch's start
    assert datamodule._episodes_done_this_epoch() == expected


def test_epoch_sampler_splits_each_step_across_processes():
    # 2 processes with 2 episodes a step use the 4 episodes one process with 4 would use
    ranks = [list(EpochSampler(8, rank=r, world_size=2)) for r in (0, 1)]
    assert ranks == [[0, 2, 4, 6], [1, 3, 5, 7]]
    assert sorted(ranks[0][:2] + ranks[1][:2]) == [0, 1, 2, 3]
    # resumed after one such step: the second step's episodes
    resumed = [list(EpochSampler(8, start=4, rank=r, world_size=2))[:2] for r in (0, 1)]
    assert sorted(resumed[0] + resumed[1]) == [4, 5, 6, 7]
