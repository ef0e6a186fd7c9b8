"""Checkpoints through the real CLI: resume (``ckpt_path=``) continues the very same run (meta-learning
on episodes and the classifier on shuffled, augmented snippets),
fine-tune (``model.init_from=``) loads weights only, and every localizer's checkpoint loads with
``weights_only=True``."""

import json
from pathlib import Path
from types import SimpleNamespace

import hydra
import lightning
import pytest
import torch
from hydra import compose, initialize_config_dir

from cli import ROOT, TINY_REACHER, train_ok
from lfo import runs
from lfo.data.episodes import EpochSampler, ShuffledEpochSampler, SnippetDataset, batches_done_this_epoch
from lfo.data.reacher_datamodule import ReacherDataModule

TINY = TINY_REACHER + ["+print_config=false", "trainer.limit_val_batches=1"]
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
# the classifier baseline, 4 snippets a step (an epoch is many more steps), augmented: stopping at
# step 2 interrupts an epoch of shuffled snippets
CLASSIFIER = [
    "model=classifier",
    "data.snippet_batch_size=4",
    "data.augment=true",
    "trainer.val_check_interval=2",
    "test=false",
]


def _train(overrides, tmp, out):
    return train_ok(TINY, overrides, tmp, out)


def _load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _interrupted_and_resumed(overrides, tmp):
    """An uninterrupted run of 4 steps, and one stopped at step 2 then resumed to step 4."""
    _train(overrides + ["trainer.max_steps=4"], tmp, tmp / "whole")
    _train(overrides + ["trainer.max_steps=2"], tmp, tmp / "first_half")
    # what an interrupted run leaves: ModelCheckpoint's save at its last validation (step 2, inside
    # epoch 0). The first half's final last.ckpt is not that: a fit ended by max_steps counts its
    # epoch as finished, so resuming it starts a new epoch.
    interrupted = f"{tmp}/first_half/checkpoints/step_000002.ckpt"
    _train(overrides + ["trainer.max_steps=4", f"ckpt_path={interrupted}"], tmp, tmp / "resumed")
    return tmp


@pytest.fixture(scope="module")
def resumed_runs(tmp_path_factory):
    return _interrupted_and_resumed(REPTILE, tmp_path_factory.mktemp("resume"))


@pytest.fixture(scope="module")
def resumed_classifier_runs(tmp_path_factory):
    return _interrupted_and_resumed(CLASSIFIER, tmp_path_factory.mktemp("resume_classifier"))


@pytest.mark.slow
@pytest.mark.parametrize(("runs_fixture", "metric_keys"), [
    ("resumed_runs", ["train/loss", "val/miou", "val/query_loss"]),
    ("resumed_classifier_runs", ["train/loss", "val/miou"]),
])
def test_resume_reaches_the_same_step_weights_and_metrics(runs_fixture, metric_keys, request):
    resumed_runs = request.getfixturevalue(runs_fixture)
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
    for key in metric_keys:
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


@pytest.fixture(scope="module")
def finetuned_runs(resumed_runs):
    """A classifier run, and a 2-way Reptile run fine-tuned from it (beside the resume runs); the log."""
    tmp = resumed_runs
    # a classifier checkpoint (head over the 4 training colours) starts a 2-way Reptile run
    _train(["model=classifier", "trainer.max_steps=2", "test=false"], tmp, tmp / "classifier")
    # lr 0: one optimizer step leaves the weights as loaded
    proc = _train(
        REPTILE + ["trainer.max_steps=1", "model.lr=0.0", f"model.init_from={tmp}/classifier/checkpoints/last.ckpt"],
        tmp, tmp / "finetuned",
    )
    return tmp, proc.stdout + proc.stderr


@pytest.mark.slow
def test_finetune_of_another_seed_warns_that_its_split_differs(finetuned_runs):
    tmp, same_seed_log = finetuned_runs
    init_from = f"model.init_from={tmp}/classifier/checkpoints/last.ckpt"
    assert "data differ from that checkpoint's training data" not in same_seed_log
    # another seed holds out other videos, some of them the classifier's training videos: said, and how to keep its split
    other = _train(REPTILE + ["trainer.max_steps=1", init_from, "seed=1"], tmp, tmp / "finetuned_seed1")
    log = other.stdout + other.stderr
    assert "data differ from that checkpoint's training data" in log and "data.split_seed: 0 in training, 1 here" in log
    kept = _train(REPTILE + ["trainer.max_steps=1", init_from, "seed=1", "data.split_seed=0"], tmp, tmp / "finetuned_kept")
    assert "data differ from that checkpoint's training data" not in kept.stdout + kept.stderr


@pytest.mark.slow
def test_finetune_loads_weights_only_without_the_head(finetuned_runs):
    tmp, log = finetuned_runs
    source = _load(tmp / "classifier/checkpoints/last.ckpt")
    tuned = _load(tmp / "finetuned/checkpoints/last.ckpt")
    # Lightning's lines once each: train.py imports it before Hydra sets up logging
    assert log.count("GPU available") == 1, log[-3000:]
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
def test_cli_checkpoints_load_with_weights_only(finetuned_runs):
    tmp, _ = finetuned_runs
    for run in ["whole", "classifier", "finetuned"]:
        module = runs.load_module(tmp / run / "checkpoints/last.ckpt")
        assert module.net is not None and sum(p.numel() for p in module.parameters()) > 0


LOCALIZER_CONFIGS = ["classifier", "rnn_classifier", "maml_cnn3d", "maml_cnn3d_head", "reptile_cnn3d", "maml_gru",
                     "reptile_gru"]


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


def _attach_trainer(datamodule, completed: int, world_size: int = 1) -> None:
    """A stand-in for the trainer of a run resumed ``completed`` steps into its epoch."""
    progress = SimpleNamespace(current=SimpleNamespace(completed=completed))
    datamodule.trainer = SimpleNamespace(
        fit_loop=SimpleNamespace(epoch_loop=SimpleNamespace(batch_progress=progress)), world_size=world_size
    )


@pytest.mark.parametrize(("completed", "world_size", "expected"), [(0, 1, 0), (1, 1, 2), (1, 2, 4), (3, 1, 0)])
def test_epoch_sampler_skips_the_batches_of_the_interrupted_epoch(completed, world_size, expected):
    # 3 batches of 2 make the epoch: a checkpoint after the last one resumes at the next epoch's start;
    # under DDP each step took a batch from every process
    sampler = EpochSampler(6, rank=0, world_size=world_size).skip_batches(completed, 2, drop_last=False)
    assert sampler.start == expected


@pytest.mark.parametrize(("completed", "first"), [(0, 0), (1, 2), (3, 0)])
def test_reacher_training_resumes_mid_epoch_where_it_stopped(completed, first, monkeypatch):
    import lfo.data.reacher_datamodule as reacher

    # the loader's wiring alone: an epoch of 6 episode indices, batches of meta_batch_size=2
    monkeypatch.setattr(reacher, "EpisodeDataset", lambda videos, n, *args, **kwargs: list(range(n)))
    datamodule = ReacherDataModule(meta_batch_size=2, episodes_per_epoch=6)
    datamodule.train_videos, datamodule._tasks = [], {reacher.TRAIN_SPLIT: {}}
    assert batches_done_this_epoch(datamodule.trainer) == 0  # no trainer attached
    _attach_trainer(datamodule, completed)
    assert batches_done_this_epoch(datamodule.trainer) == completed
    # after 3 steps the epoch was done: nothing skipped (Lightning's set_epoch starts the next one)
    assert next(iter(datamodule.train_dataloader().sampler)) == first


def test_activitynet_training_resumes_mid_epoch_where_it_stopped():
    from lfo.data.activitynet_datamodule import ActivityNetDataModule

    datamodule = ActivityNetDataModule(batch_size=4)
    assert list(datamodule._loader(range(20), 4, train=True).sampler)[:2] == [0, 1]
    _attach_trainer(datamodule, completed=2)  # 2 of the epoch's 5 steps taken
    resumed = datamodule._loader(range(20), 4, train=True).sampler
    assert list(resumed)[:2] == [8, 9] and len(resumed) == 20
    _attach_trainer(datamodule, completed=3)  # one item a step (train_sampling=snippets)
    assert list(datamodule._loader(range(20), None, train=True).sampler)[0] == 3


def test_shuffled_sampler_orders_each_epoch_from_the_seed_and_resumes_in_that_order():
    sampler = ShuffledEpochSampler(10, seed=3)
    epoch0 = list(sampler)
    assert sorted(epoch0) == list(range(10)) and epoch0 != list(range(10))
    assert list(ShuffledEpochSampler(10, seed=3)) == epoch0  # a function of the seed only
    assert list(ShuffledEpochSampler(10, seed=4)) != epoch0
    sampler.set_epoch(1)
    epoch1 = list(sampler)
    # stream positions of epoch 1 (the dataset takes index % n), in another order
    assert sorted(epoch1) == list(range(10, 20)) and [i - 10 for i in epoch1] != epoch0
    # resumed after 2 steps of 2 snippets: the rest of the same order (a fresh sampler, as after a restart)
    resumed = ShuffledEpochSampler(10, seed=3).skip_batches(2, batch_size=2, drop_last=True)
    assert list(resumed)[:6] == epoch0[4:]
    resumed.set_epoch(1)
    assert list(resumed) == epoch1  # only the resumed epoch skips
    # a checkpoint of the epoch's last step (5 steps of 2) resumes at the next epoch's start
    assert ShuffledEpochSampler(10, seed=3).skip_batches(5, batch_size=2, drop_last=True).start == 0
    assert ShuffledEpochSampler(10, seed=3).skip_batches(3, batch_size=3, drop_last=True).start == 0
    assert ShuffledEpochSampler(10, seed=3).skip_batches(3, batch_size=3, drop_last=False).start == 9
    # 2 processes share each epoch's order as EpochSampler shares the stream
    ranks = [list(ShuffledEpochSampler(8, seed=0, rank=r, world_size=2)) for r in (0, 1)]
    single = list(ShuffledEpochSampler(8, seed=0))
    assert ranks == [single[0::2], single[1::2]]


@pytest.fixture
def tiny_snippet_videos():
    from lfo.data.episodes import SnippetVideo

    rng = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 255, (40, 8, 8, 3), dtype=torch.uint8, generator=rng).numpy()
    labels = torch.tensor([5] * 20 + [7] * 20).numpy()
    return [SnippetVideo.from_frames(frames, labels, task_id=0, length=4, stride=4)], [5, 7]


def test_snippet_augmentation_follows_the_stream_position(tiny_snippet_videos):
    videos, classes = tiny_snippet_videos
    dataset = SnippetDataset(videos, classes, augment=True, seed=0)
    n = len(dataset)
    for index in (0, n + 0, 3 * n + 1):
        x, y = dataset[index]
        again, y_again = SnippetDataset(videos, classes, augment=True, seed=0)[index]
        assert torch.equal(x, again) and y == y_again == dataset.targets[index % n]
    # the same snippet in other epochs: the same label, other symmetries (8 possible)
    views = {tuple(dataset[epoch * n][0].flatten().tolist()) for epoch in range(8)}
    assert len(views) > 1
    assert {dataset[epoch * n][1] for epoch in range(8)} == {dataset.targets[0]}


def test_epoch_sampler_splits_each_step_across_processes():
    # 2 processes with 2 episodes a step use the 4 episodes one process with 4 would use
    ranks = [list(EpochSampler(8, rank=r, world_size=2)) for r in (0, 1)]
    assert ranks == [[0, 2, 4, 6], [1, 3, 5, 7]]
    assert sorted(ranks[0][:2] + ranks[1][:2]) == [0, 1, 2, 3]
    # resumed after one such step: the second step's episodes
    resumed = [list(EpochSampler(8, start=4, rank=r, world_size=2))[:2] for r in (0, 1)]
    assert sorted(resumed[0] + resumed[1]) == [4, 5, 6, 7]
