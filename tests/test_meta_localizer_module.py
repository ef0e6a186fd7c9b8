"""MetaLocalizer (MAML / Reptile LightningModule) through the real episodes code and a real Trainer.

Small data built here with `lfo.data.episodes`: feature sequences for the GRU net (cheap) and
random-pixel reacher-like snippet videos for the paper's 3D CNN.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

from lfo.data.episodes import (
    EpisodeDataset,
    EpochSampler,
    EvaluationDataset,
    ItemSequence,
    SnippetVideo,
    collate_episodes,
    dihedral,
    evaluation_pairs,
    make_episode,
)
from lfo.decoding import HoldOutClassDataset
from lfo.errors import LfoInputError
from lfo.meta import masked_cross_entropy
from lfo.models.meta_localizer_module import MetaLocalizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

FEATURE_DIM = 8
GRU_SPEC = {"name": "gru", "input_dim": FEATURE_DIM, "n_way": 2, "fc_dim": 16, "hidden_dim": 16}
CNN_SPEC = {"name": "cnn3d", "n_way": 2}


def feature_sequences(n_tasks=2, videos_per_task=3, seed=0):
    """Videos of two segments (one per class of the task); features = class centre + noise."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(2 * n_tasks, FEATURE_DIM)).astype(np.float32)
    sequences = []
    for task in range(n_tasks):
        classes = (2 * task, 2 * task + 1)
        for _ in range(videos_per_task):
            order = rng.permutation(classes)
            lengths = rng.integers(4, 8, size=2)
            labels = np.repeat(order, lengths)
            values = centres[labels] + 0.3 * rng.normal(size=(len(labels), FEATURE_DIM)).astype(np.float32)
            sequences.append(ItemSequence(torch.from_numpy(values), labels, task))
    return sequences


def snippet_videos(n_videos=2, frames=48, seed=0):
    """One task, random pixels, two goals of 24 frames each: 4 pure 16-frame snippets per video."""
    rng = np.random.default_rng(seed)
    videos = []
    for _ in range(n_videos):
        pixels = rng.integers(0, 256, size=(frames, 64, 64, 3), dtype=np.uint8)
        labels = np.repeat(rng.permutation([0, 1]), frames // 2)
        videos.append(SnippetVideo.from_frames(pixels, labels, task_id=0))
    return videos


class EpisodeDataModule(L.LightningDataModule):
    """Training episodes and two evaluation sets, the way the reacher DataModule presents them."""

    test_set_names = ["same_task", "unseen_task"]
    n_way = 2

    def __init__(self, sequences, batch_size=2, episodes_per_epoch=4, hold_out=False):
        super().__init__()
        self.sequences, self.batch_size, self.episodes_per_epoch = sequences, batch_size, episodes_per_epoch
        self.hold_out = hold_out

    def train_dataloader(self):
        dataset = EpisodeDataset(self.sequences, self.episodes_per_epoch, seed=0)
        return DataLoader(
            dataset, self.batch_size, sampler=EpochSampler(self.episodes_per_epoch), collate_fn=collate_episodes
        )

    def _evaluation(self, seed):
        dataset = EvaluationDataset(self.sequences, evaluation_pairs(self.sequences, repeats=2, max_pairs_per_task=2, seed=seed))
        if self.hold_out:
            dataset = HoldOutClassDataset(dataset)
        return DataLoader(dataset, self.batch_size, collate_fn=collate_episodes)

    def val_dataloader(self):
        return self._evaluation(seed=1)

    def test_dataloader(self):
        return [self._evaluation(seed=2), self._evaluation(seed=3)]


def _trainer(tmp_path, inference_mode=False, max_steps=2):
    return L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        limit_val_batches=1,
        limit_test_batches=2,
        inference_mode=inference_mode,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )


def _batch(sequences, n=2):
    dataset = EvaluationDataset(sequences, evaluation_pairs(sequences, repeats=1, max_pairs_per_task=1))
    return collate_episodes([dataset[i] for i in range(n)])




# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ["maml", "reptile"])
def test_fit_and_test_with_a_real_trainer_gru(tmp_path, algorithm):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm=algorithm, inner_lr=0.1, inner_steps=2, lr=1e-3)
    trainer = _trainer(tmp_path)
    data = EpisodeDataModule(feature_sequences())
    trainer.fit(model, datamodule=data)
    assert trainer.global_step == 2
    metrics = trainer.callback_metrics
    for key in ("train/loss", "train/query_loss", "train/support_loss", "val/miou", "val/acc", "val/miou_smoothed"):
        assert torch.isfinite(metrics[key]), key

    trainer.test(model, datamodule=data)
    metrics = trainer.callback_metrics
    for name in EpisodeDataModule.test_set_names:
        for metric in ("miou", "acc", "miou_smoothed", "f1@10", "f1@50_smoothed", "map@50"):
            assert 0.0 <= metrics[f"test/{metric}_{name}"] <= 1.0, (metric, name)
            assert metrics[f"test/{metric}_{name}_std"] >= 0.0
    assert "test/none_precision_same_task" not in metrics  # none_threshold is off


@pytest.mark.parametrize("algorithm", ["maml", "reptile"])
def test_fit_with_the_papers_cnn_and_reload_the_checkpoint(tmp_path, algorithm):
    init = tmp_path / "classifier.ckpt"
    torch.save({"state_dict": MetaLocalizer(net=CNN_SPEC).state_dict()}, init)
    torch.manual_seed(0)
    # n_way null: taken from the datamodule at setup, then stored in the hyper-parameters
    model = MetaLocalizer(net={"name": "cnn3d", "n_way": None}, algorithm=algorithm, inner_steps=1, init_from=str(init))
    trainer = _trainer(tmp_path, max_steps=1)
    trainer.fit(model, datamodule=EpisodeDataModule(snippet_videos(), batch_size=2, episodes_per_epoch=2))
    assert torch.isfinite(trainer.callback_metrics["train/query_loss"])
    assert 0.0 <= trainer.callback_metrics["val/miou"] <= 1.0

    path = tmp_path / "meta.ckpt"
    trainer.save_checkpoint(path)
    init.unlink()  # the checkpoint holds the weights: loading it must not need the init file
    loaded = MetaLocalizer.load_from_checkpoint(path, weights_only=True)
    assert loaded.hparams.algorithm == algorithm and loaded.hparams.net == CNN_SPEC
    assert loaded.hparams.init_from is None
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("algorithm", ["maml", "reptile"])
def test_a_training_step_changes_every_weight_and_meta_training_lowers_the_query_loss(algorithm):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm=algorithm, inner_lr=0.1, inner_steps=2, lr=3e-3)
    logged = {}
    model.log = lambda name, value, **kwargs: logged.__setitem__(name, float(value))
    batch = _batch(feature_sequences(), n=2)
    optimizer = model.configure_optimizers()
    query_losses = []  # the adapted copies' target loss (MAML: the loss itself; Reptile: in-sample)
    for _ in range(15):
        optimizer.zero_grad()
        model.training_step(batch, 0).backward()
        if not query_losses:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.net.parameters())
            with torch.no_grad():  # the adapted copies', not the meta-net's own
                unadapted = np.mean([masked_cross_entropy(model.net(qx), qy).item()
                                     for _, _, qx, qy in model._episodes(batch)])
            assert abs(logged["train/query_loss"] - unadapted) > 1e-3
        optimizer.step()
        query_losses.append(logged["train/query_loss"])
    assert query_losses[-1] < query_losses[0] - 0.1


def test_head_only_inner_loop_adapts_the_head_and_meta_trains_every_weight():
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm="maml", inner_params="head", inner_lr=0.5, inner_steps=3)
    model.log = lambda *args, **kwargs: None
    batch = _batch(feature_sequences(), n=2)
    model.training_step(batch, 0).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.net.parameters())

    real = batch["support_mask"][0]
    support_x, support_y = batch["support_x"][0][real], batch["support_y"][0][real]
    adapted = model.adapt(support_x, support_y)
    adapted_backbone = dict(adapted[0].named_parameters())
    for name, weight in model.net.backbone.named_parameters():
        assert torch.equal(adapted_backbone[name], weight), name
    head_before = model.net.head.weight
    assert not torch.equal(dict(adapted[1].named_parameters())["module.weight"], head_before)
    with torch.no_grad():
        before = nn.functional.cross_entropy(model.net(support_x), support_y)
        after = nn.functional.cross_entropy(adapted(support_x), support_y)
    assert after < before


def test_validation_adapts_even_under_inference_mode(tmp_path):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm="maml", inner_lr=0.5, inner_steps=5)

    def val_miou(inference_mode):
        trainer = _trainer(tmp_path, inference_mode=inference_mode)
        trainer.validate(model, datamodule=EpisodeDataModule(feature_sequences()), verbose=False)
        return float(trainer.callback_metrics["val/miou"])

    under_inference_mode = val_miou(True)
    assert under_inference_mode == pytest.approx(val_miou(False))  # the same adaptation either way
    model.adapt = lambda support_x, support_y, video=None: model.net  # no adaptation at all
    assert abs(val_miou(False) - under_inference_mode) > 0.05  # so adapting changes these labels


class TwoValidationSets(EpisodeDataModule):
    """val_dataloader() as the reacher DataModule gives it with data.unseen_val_colors set."""

    val_set_names = ["val", "val_unseen"]

    def __init__(self, sequences, unseen_sequences):
        super().__init__(sequences)
        self.unseen = EpisodeDataModule(unseen_sequences)

    def val_dataloader(self):
        return [self._evaluation(seed=1), self.unseen._evaluation(seed=1)]


def test_each_validation_set_logs_under_its_own_prefix(tmp_path):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm="maml", inner_lr=0.5, inner_steps=5)
    seen, unseen = feature_sequences(seed=0), feature_sequences(seed=5)

    def validate(datamodule) -> dict[str, float]:
        trainer = _trainer(tmp_path)
        trainer.validate(model, datamodule=datamodule)
        return {k: float(v) for k, v in trainer.callback_metrics.items()}

    both = validate(TwoValidationSets(seen, unseen))
    assert not any("dataloader_idx" in key for key in both)
    assert both["val_unseen/miou"] == pytest.approx(validate(EpisodeDataModule(unseen))["val/miou"])
    assert both["val/miou"] == pytest.approx(validate(EpisodeDataModule(seen))["val/miou"])
    assert both["val/miou"] != pytest.approx(both["val_unseen/miou"])


def test_auto_settings_are_chosen_on_the_first_validation_set_only(tmp_path):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm="maml", inner_lr=0.5, inner_steps=5, decoding="auto")
    seen, unseen = feature_sequences(seed=0), feature_sequences(seed=5)
    scores = {}
    for name, datamodule in (("both", TwoValidationSets(seen, unseen)), ("seen", EpisodeDataModule(seen)),
                             ("unseen", EpisodeDataModule(unseen))):
        _trainer(tmp_path).test(model, datamodule=datamodule)
        scores[name] = [row["miou_smoothed"] for row in model.decoding_scores]
    assert scores["both"] == pytest.approx(scores["seen"])
    assert scores["both"] != pytest.approx(scores["unseen"])


def test_auto_settings_with_no_validation_batches_name_the_limit(tmp_path):
    model = MetaLocalizer(net=GRU_SPEC, decoding="auto", inner_params="head")
    trainer = L.Trainer(accelerator="cpu", limit_val_batches=0, limit_test_batches=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        default_root_dir=tmp_path)
    with pytest.raises(LfoInputError, match="trainer.limit_val_batches=0"):
        trainer.test(model, datamodule=EpisodeDataModule(feature_sequences()))
    assert not model._feature_cache.active  # the failed test keeps no features


def test_eval_symmetries_auto_chooses_the_views_of_best_validation_miou(tmp_path):
    torch.manual_seed(0)
    settings = dict(net=CNN_SPEC, algorithm="maml", inner_params="head", inner_steps=5, inner_lr=0.5, decoding="viterbi",
                    switch_penalty=1.0)
    data = EpisodeDataModule(snippet_videos(n_videos=3))
    auto = MetaLocalizer(eval_symmetries="auto", eval_symmetries_grid=[1, 4], **settings)
    assert auto.eval_symmetries == 1  # until chosen
    weights = {k: v.clone() for k, v in auto.state_dict().items()}

    def val_miou(views: int) -> float:
        fixed = MetaLocalizer(eval_symmetries=views, **settings)
        fixed.load_state_dict(weights)
        trainer = _trainer(tmp_path)
        trainer.validate(fixed, datamodule=data)
        return float(trainer.callback_metrics["val/miou"])

    trainer = _trainer(tmp_path)
    trainer.test(auto, datamodule=data)
    scores = {row["eval_symmetries"]: row["miou"] for row in auto.eval_symmetries_scores}
    assert scores == {1: pytest.approx(val_miou(1)), 4: pytest.approx(val_miou(4))}
    assert scores[1] != pytest.approx(scores[4])
    assert auto.eval_symmetries == max(scores, key=lambda views: (scores[views], -views))
    assert float(trainer.callback_metrics["test/eval_symmetries"]) == auto.eval_symmetries
    assert float(trainer.callback_metrics["test/val_miou_symmetries_4"]) == pytest.approx(scores[4])


@pytest.mark.parametrize("hold_out, views", [(False, 2), (True, 2), (False, "auto")])
def test_head_only_evaluation_computes_each_videos_features_once_with_the_same_numbers(tmp_path, hold_out, views):
    torch.manual_seed(0)
    # auto: the views (1 or 2) and the decoding are chosen on validation episodes before the test, cached too
    choices = dict(eval_symmetries_grid=[1, 2], decoding="auto") if views == "auto" else dict(decoding="viterbi")
    settings = dict(net=CNN_SPEC, algorithm="maml", inner_params="head", inner_steps=2, inner_lr=0.5,
                    eval_symmetries=views, switch_penalty=1.0, **choices)
    data = EpisodeDataModule(snippet_videos(n_videos=3), hold_out=hold_out)
    cached, uncached = MetaLocalizer(**settings), MetaLocalizer(**settings)
    uncached.load_state_dict(cached.state_dict())
    uncached._start_feature_cache = lambda: None  # every pair computes its own features, as before the cache
    results, forwards, probabilities = {}, {}, {}
    for name, model in (("cached", cached), ("uncached", uncached)):
        forwards[name], probabilities[name] = [], []
        model.net.backbone.register_forward_hook(lambda *_, log=forwards[name]: log.append(1))

        def recorded(*args, _localize=model.localize, _log=probabilities[name], **kwargs):
            _log.append(_localize(*args, **kwargs))  # every pair's probabilities: validation, choices, test
            return _log[-1]

        model.localize = recorded
        trainer = _trainer(tmp_path)
        trainer.validate(model, datamodule=data)
        results[name] = {k: float(v) for k, v in trainer.callback_metrics.items()}
        trainer.test(model, datamodule=data)
        results[name].update({k: float(v) for k, v in trainer.callback_metrics.items()})
        assert not model._feature_cache.active  # nothing outlives the evaluation
    assert "val/miou" in results["cached"] and "test/miou_same_task" in results["cached"]
    np.testing.assert_equal(results["cached"], results["uncached"])  # exactly (nan where a sweep has no "none")
    assert len(probabilities["cached"]) == len(probabilities["uncached"]) > 0
    assert all(torch.equal(a, b) for a, b in zip(probabilities["cached"], probabilities["uncached"]))
    if views == "auto":
        assert "test/val_miou_symmetries_2" in results["cached"]
        assert len(forwards["cached"]) < len(forwards["uncached"])
        return
    # what was evaluated: the first validation batch (limit_val_batches=1) and both test sets
    sets = [[next(iter(data.val_dataloader()))], *(list(loader) for loader in data.test_dataloader())]
    pairs = sum(batch["support_x"].shape[0] for batches in sets for batch in batches)
    videos = {(i, video) for i, batches in enumerate(sets) for batch in batches
              for side in ("support", "query") for video in batch[f"{side}_video"].tolist() if video >= 0}
    assert len(forwards["uncached"]) == views * 2 * pairs
    # one forward per (set, video, view); a demo cut short by hold_out_class is no whole video: its own
    assert len(forwards["cached"]) == views * len(videos) + (views * pairs if hold_out else 0)
    assert len(forwards["cached"]) < len(forwards["uncached"])


def test_evaluation_uses_batch_statistics_and_does_not_touch_the_weights():
    torch.manual_seed(0)
    model = MetaLocalizer(net=CNN_SPEC, algorithm="maml", inner_steps=1).eval()
    batch = _batch(snippet_videos(), n=1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    probs = model.localize(batch["support_x"][0], batch["support_y"][0], batch["query_x"][0])
    assert probs.shape == (4, 2) and torch.allclose(probs.sum(-1), torch.ones(4))
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    # batch statistics: a snippet's probabilities depend on the other snippets of its video
    alone = model.localize(batch["support_x"][0], batch["support_y"][0], batch["query_x"][0][:2])
    assert not torch.allclose(alone, probs[:2])


@pytest.mark.parametrize("algorithm, inner_params", [("maml", "all"), ("maml", "head"), ("reptile", "all")])
def test_symmetry_ensemble_is_invariant_to_turning_both_videos(algorithm, inner_params):
    """eval_symmetries=8 averages over the whole group of the square, so a quarter turn of demo and
    target together leaves its probabilities unchanged (to float rounding); one view does not have
    that property. Under inference mode, as a Trainer with inference_mode=True runs validation."""
    torch.manual_seed(0)
    batch = _batch(snippet_videos(), n=1)
    support_x, support_y, query_x = batch["support_x"][0], batch["support_y"][0], batch["query_x"][0]
    turned = [dihedral(support_x, 1), support_y, dihedral(query_x, 1)]
    options = dict(net=CNN_SPEC, algorithm=algorithm, inner_params=inner_params, inner_lr=0.5, inner_steps=2)
    one_view = MetaLocalizer(**options).eval()
    ensemble = MetaLocalizer(**options, eval_symmetries=8).eval()
    ensemble.load_state_dict(one_view.state_dict())

    with torch.inference_mode():
        plain = one_view.localize(support_x, support_y, query_x)
        assert not torch.allclose(one_view.localize(*turned), plain, atol=1e-4)
        averaged = ensemble.localize(support_x, support_y, query_x)
        assert not torch.allclose(averaged, plain, atol=1e-4)
        assert torch.allclose(ensemble.localize(*turned), averaged, atol=1e-6)
    assert torch.allclose(averaged.sum(-1), torch.ones(len(averaged)))
    # the callers that adapt and label separately (lfo.localize, localized clips) get the ensemble too
    adapted = ensemble.adapt(support_x, support_y)
    assert torch.allclose(ensemble.class_probabilities(adapted, query_x), averaged, atol=1e-6)


def test_symmetry_ensemble_refuses_inputs_that_are_not_square_images():
    with pytest.raises(ValueError, match="model.eval_symmetries=2 .*'gru'"):
        MetaLocalizer(net=GRU_SPEC, eval_symmetries=2)
    model = MetaLocalizer(net=CNN_SPEC, eval_symmetries=2)
    wide = torch.zeros(4, 3, 16, 64, 48)
    with pytest.raises(ValueError, match="H == W"):
        model.adapt(wide, torch.tensor([0, 0, 1, 1]))


def test_init_from_loads_the_backbone_and_leaves_the_head_fresh(tmp_path, caplog):
    torch.manual_seed(1)
    source = MetaLocalizer(net=CNN_SPEC)
    path = tmp_path / "classifier.ckpt"
    torch.save({"state_dict": source.state_dict()}, path)

    torch.manual_seed(2)
    fresh = MetaLocalizer(net=CNN_SPEC)
    torch.manual_seed(2)
    with caplog.at_level(logging.INFO, logger="lfo.models.checkpoints"):
        model = MetaLocalizer(net=CNN_SPEC, init_from=str(path))
    for name, weight in model.net.backbone.state_dict().items():
        assert torch.equal(weight, source.net.backbone.state_dict()[name]), name
    for name, weight in model.net.head.state_dict().items():
        assert torch.equal(weight, fresh.net.head.state_dict()[name]), name
    assert not torch.equal(model.net.head.weight, source.net.head.weight)  # (biases start at zero in both)
    assert "head.weight" in caplog.text  # reported as missing (left fresh)


def test_none_of_the_above_on_episodes_whose_demo_lacks_a_goal(tmp_path):
    torch.manual_seed(0)
    model = MetaLocalizer(net=GRU_SPEC, algorithm="maml", inner_lr=0.5, inner_steps=3, none_threshold=0.75)
    data = EpisodeDataModule(feature_sequences(), hold_out=True)
    trainer = _trainer(tmp_path)
    trainer.test(model, datamodule=data)
    metrics = trainer.callback_metrics
    for name in EpisodeDataModule.test_set_names:
        # the test labels "none" at the model's threshold: its metrics are the sweep's row at 0.75
        (at_threshold,) = model.none_threshold_sweep(name, [0.75])
        for key in ("none_recall", "none_precision"):
            assert float(metrics[f"test/{key}_{name}"]) == pytest.approx(at_threshold[key], nan_ok=True), (name, key)
    rows = model.none_threshold_sweep("same_task", [0.5, 0.75, 0.99])
    assert rows[0]["none_recall"] != rows[2]["none_recall"]  # so the threshold in use matters
    assert [row["threshold"] for row in rows] == [0.5, 0.75, 0.99]
    # the held-out class is never predicted; a higher threshold finds more of its snippets
    assert rows[0]["none_recall"] <= rows[1]["none_recall"] <= rows[2]["none_recall"]
    assert rows[2]["none_recall"] > 0.5
    for probs, target in model.test_predictions["same_task"]:
        assert (target == -1).any()
        assert (probs == 0.0).all(axis=0).any()  # one class column is zero: the held-out one


def test_episode_of_another_width_is_a_clear_error():
    model = MetaLocalizer(net=GRU_SPEC)
    sequences = feature_sequences()
    episode = make_episode(sequences[0], sequences[1], class_order=[0, 1, 2])
    with pytest.raises(ValueError, match="n_way=3"):
        model.training_step(collate_episodes([episode]), 0)


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"algorithm": "protonet"}, "model.algorithm"),
        ({"reptile_inner_optimizer": "rmsprop"}, "model.reptile_inner_optimizer"),
        ({"decoding": "crf"}, "model.decoding"),
        ({"none_threshold": 1.5}, "model.none_threshold"),
        ({"inner_steps": 0}, "model.inner_steps"),
        ({"eval_symmetries": 9}, "model.eval_symmetries"),
        ({"eval_symmetries": 0}, "model.eval_symmetries"),
        ({"eval_symmetries": "best"}, "model.eval_symmetries"),
        ({"eval_symmetries": "auto", "eval_symmetries_grid": [1, 1]}, "model.eval_symmetries_grid"),
        ({"eval_symmetries": "auto", "eval_symmetries_grid": []}, "model.eval_symmetries_grid"),
        ({"algorithm": "reptile", "inner_params": "head"}, "model.inner_params"),
        ({"switch_penalty": -1.0}, "model.switch_penalty"),
        ({"median_window": 4}, "model.median_window"),
        ({"median_window": 0}, "model.median_window"),
    ],
)
def test_bad_hyperparameters_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        MetaLocalizer(net=GRU_SPEC, **bad)


def test_running_batchnorm_statistics_are_refused():
    # adaptation uses each batch's statistics in every mode: running ones would only be overwritten
    with pytest.raises(LfoInputError, match="model.net.norm=running"):
        MetaLocalizer(net={"name": "cnn3d", "n_way": 2, "norm": "running"})
    MetaLocalizer(net={"name": "cnn3d", "n_way": 2, "norm": "group"})


@pytest.mark.slow
@pytest.mark.parametrize("model", ["maml_cnn3d", "reptile_cnn3d"])
def test_train_through_the_real_configs_on_reacher_videos(model, tmp_path, request):
    """configs/train.yaml + model=<model> + data=reacher on tiny real pybullet videos (preset A, 3
    tasks, 4 videos each, in the pytest cache like tests/test_reacher_datamodule.py), then eval."""
    from hydra import compose, initialize_config_dir

    from lfo.training import evaluate, train

    data_dir = request.config.cache.mkdir("lfo_reacher_tiny")
    tiny = [
        "data.videos_per_task=4", "+data.dataset_overrides.n_tasks=3", "data.meta_batch_size=2",
        "data.eval_batch_size=2", "data.eval_repeats=1", "data.max_pairs_per_task=2", "data.val_max_pairs_per_task=2",
        "trainer.accelerator=cpu", "trainer.limit_val_batches=1", "trainer.limit_test_batches=1", "logger=none",
        f"paths.data_dir={data_dir}", "+print_config=false",
    ]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=[f"model={model}", "trainer.max_steps=1", "trainer.val_check_interval=1", "callbacks.progress_bar=null", *tiny,
                       f"paths.output_dir={tmp_path / 'train'}"],
        )
    metrics = train(cfg)
    assert cfg.data.train_sampling == "episodes"
    for key in ("train/query_loss", "val/miou", "test/miou_same_task", "test/miou_unseen_task",
                "test/miou_smoothed_same_task", "test/f1@50_unseen_task"):
        assert np.isfinite(metrics[key]), key
    checkpoint = tmp_path / "train" / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=[f"ckpt_path={checkpoint}", *tiny, f"paths.output_dir={tmp_path / 'eval'}"])
    evaluate(cfg)
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert 0.0 <= written["test/miou_same_task"] <= 1.0
