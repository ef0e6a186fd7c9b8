"""The 3D CNN, the net registry, init_from and the classifier baseline through a real Trainer."""

from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

from lfo.data.episodes import (
    EvaluationDataset,
    EvaluationPair,
    SnippetDataset,
    SnippetVideo,
    collate_episodes,
    collate_snippets,
    evaluation_pairs,
)
from lfo.errors import LfoInputError
from lfo.models.checkpoints import init_from_checkpoint
from lfo.models.classifier_module import ClassifierLocalizer, nearest_snippet_labels, nearest_snippet_pair_metrics
from lfo.models.components.cnn3d import Cnn3d
from lfo.models.components.registry import build_net




def test_nearest_snippet_labels_hand_case():
    support = torch.tensor([[0.0, 0.0], [10.0, 0.0], [5.0, 5.0]])
    labels = torch.tensor([0, 1, -1])  # the "none" demo snippet is ignored
    query = torch.tensor([[1.0, 0.0], [9.0, 0.0], [4.0, 0.0], [5.0, 4.0]])
    pred, scores = nearest_snippet_labels(support, labels, query, n_way=3)
    assert pred.tolist() == [0, 1, 0, 0]
    assert scores[0, :2].tolist() == pytest.approx([-1.0, -9.0])
    assert torch.isinf(scores[:, 2]).all()  # class 2 has no demo snippet
    assert (scores.softmax(1)[:, 2] == 0).all()
    with pytest.raises(ValueError, match="labelled demo snippet"):
        nearest_snippet_labels(support, torch.full((3,), -1), query, 2)


def test_nearest_snippet_pair_metrics_scores_one_pair_in_its_class_order():
    videos = [SimpleNamespace(labels=np.array([7, 7, 3])), SimpleNamespace(labels=np.array([3, 7, 7, 3]))]
    features = [torch.tensor([[0.0], [0.1], [5.0]]), torch.tensor([[4.9], [0.2], [5.2], [5.1]])]
    # class order (3, 7): colour 3 is local class 0; the target's third snippet is wrongly nearest colour 3
    pair = EvaluationPair(repeat=0, task_id=0, demo=0, target=1, class_order=(3, 7))
    metrics = nearest_snippet_pair_metrics(pair, videos, features)
    assert metrics["acc"] == pytest.approx(3 / 4)
    assert metrics["miou"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    swapped = nearest_snippet_pair_metrics(EvaluationPair(0, 0, 0, 1, (7, 3)), videos, features)
    assert swapped == pytest.approx(metrics)  # the class order renames the classes, nothing else


def test_cnn3d_shapes_init_and_batch_statistics():
    torch.manual_seed(0)
    net = build_net({"name": "cnn3d", "n_way": 4})
    assert isinstance(net, Cnn3d) and isinstance(net.head, nn.Linear)
    x = torch.rand(5, 3, 16, 64, 64)
    assert net(x).shape == (5, 4) and net.features(x).shape == (5, 256)
    assert net.backbone[-2].in_features == 1024  # 16 channels x 16 frames x 2 x 2
    weights = net.backbone[0].weight
    assert abs(float(weights.detach().std()) - 0.02) < 0.002 and float(net.backbone[0].bias.detach().abs().max()) == 0.0
    # batch statistics in eval mode too: a snippet's features depend on its batch
    net.eval()
    assert not torch.allclose(net.features(x[:2]), net.features(x)[:2])
    assert not any(isinstance(b, torch.Tensor) and b.numel() > 1 for b in net.buffers())
    with pytest.raises(ValueError, match="expected snippets"):
        net(torch.rand(2, 3, 8, 64, 64))


def test_cnn3d_widths_are_configurable_and_checked():
    net = build_net({"name": "cnn3d", "n_way": 2, "channels": [32, 32, 8]})
    assert [m.out_channels for m in net.backbone if isinstance(m, nn.Conv3d)] == [32, 32, 8]
    assert net.backbone[-2].in_features == 8 * 16 * 2 * 2
    assert net(torch.rand(2, 3, 16, 64, 64)).shape == (2, 2)
    for bad in ([8, 16], [8, 0, 16]):
        with pytest.raises(ValueError, match="model.net.channels: expected 3 positive integers"):
            build_net({"name": "cnn3d", "n_way": 2, "channels": bad})


def test_build_net_errors():
    with pytest.raises(ValueError, match="expected one of"):
        build_net({"name": "nope"})
    with pytest.raises(ValueError, match="bad keys"):
        build_net({"name": "cnn3d", "n_way": 2, "depth": 3})


@pytest.mark.parametrize("bad, key", [({"switch_penalty": -1.0}, "model.switch_penalty"),
                                      ({"median_window": 4}, "model.median_window"),
                                      ({"decoding": "crf"}, "model.decoding")])
def test_bad_smoothing_settings_are_refused_before_training(bad, key):
    # else a wrong median window would surface only at the first validation, after training steps
    with pytest.raises(LfoInputError, match=key):
        ClassifierLocalizer({"name": "cnn3d", "n_way": 2}, **bad)


def test_init_from_loads_backbone_and_leaves_head_fresh(tmp_path):
    torch.manual_seed(0)
    source = ClassifierLocalizer({"name": "cnn3d", "n_way": 4})
    path = tmp_path / "classifier.ckpt"
    torch.save({"state_dict": source.state_dict()}, path)
    torch.manual_seed(1)
    target = build_net({"name": "cnn3d", "n_way": 2})
    fresh_head = target.head.weight.clone()
    report = init_from_checkpoint(target, path)
    assert report.missing == ["head.bias", "head.weight"] and report.unexpected == []
    for key, value in source.net.backbone.state_dict().items():
        assert torch.equal(target.backbone.state_dict()[key], value)
    assert torch.equal(target.head.weight, fresh_head)
    # through the module's own key
    module = ClassifierLocalizer({"name": "cnn3d", "n_way": 2}, init_from=str(path))
    assert torch.equal(module.net.backbone[0].weight, source.net.backbone[0].weight)
    with pytest.raises(LfoInputError, match="model.init_from=.*missing.ckpt: no such checkpoint file"):
        init_from_checkpoint(target, tmp_path / "missing.ckpt")
    torch.save({"state_dict": {"other.weight": torch.zeros(1)}}, tmp_path / "foreign.ckpt")
    with pytest.raises(ValueError, match="no 'backbone.' weights"):
        init_from_checkpoint(target, tmp_path / "foreign.ckpt")
    # a wider classifier: the error names the shapes and the checkpoint's net spec
    wide = ClassifierLocalizer({"name": "cnn3d", "n_way": 4, "channels": [16, 16, 16]})
    torch.save({"state_dict": wide.state_dict(), "hyper_parameters": dict(wide.hparams)}, tmp_path / "wide.ckpt")
    with pytest.raises(LfoInputError, match=r"another shape.*'channels': \[16, 16, 16\].*model.net.channels"):
        init_from_checkpoint(target, tmp_path / "wide.ckpt")
    # another architecture: its backbone keys barely overlap, so nothing is loaded in silence
    gru = ClassifierLocalizer({"name": "gru", "input_dim": 8, "n_way": 4})
    torch.save({"state_dict": gru.state_dict(), "hyper_parameters": dict(gru.hparams)}, tmp_path / "gru.ckpt")
    with pytest.raises(LfoInputError, match=r"init_from=.*gru.ckpt: \d+ of the net's backbone weights are not in it.*'gru'"):
        init_from_checkpoint(target, tmp_path / "gru.ckpt")



# ----------------------------------------------------------------------------------------------
# end to end on synthetic coloured videos (the real ReacherDataModule: test_reacher_datamodule.py)

COLOURS = np.array([[230, 30, 30], [30, 230, 30], [30, 30, 230], [230, 230, 30], [230, 30, 230], [30, 230, 230]])


def coloured_video(task_id, classes, rng, frames_per_subtask=(40, 70)):
    """Frames of the current class's colour (a blob at a random place) on a grey background."""
    order = rng.permutation(classes)
    lengths = rng.integers(*frames_per_subtask, size=len(order))
    labels = np.repeat(order, lengths)
    frames = np.full((len(labels), 64, 64, 3), 90, dtype=np.uint8)
    for t, label in enumerate(labels):
        y, x = rng.integers(8, 48, size=2)
        frames[t, y : y + 12, x : x + 12] = COLOURS[label]
    return SnippetVideo.from_frames(frames, labels, task_id)


class ColouredVideos(L.LightningDataModule):
    """Two-colour tasks; train on tasks 0-1 (colours 0-3), test on them and on task 2 (colours 4-5)."""

    test_set_names = ["same_task", "unseen_task"]
    n_train_classes = 4

    def __init__(self, seed=0):
        super().__init__()
        rng = np.random.default_rng(seed)
        self.train = [coloured_video(t, [2 * t, 2 * t + 1], rng) for t in (0, 1) for _ in range(3)]
        self.heldout = [coloured_video(t, [2 * t, 2 * t + 1], rng) for t in (0, 1) for _ in range(2)]
        self.unseen = [coloured_video(2, [4, 5], rng) for _ in range(3)]

    def train_dataloader(self):
        return DataLoader(SnippetDataset(self.train, [0, 1, 2, 3]), batch_size=8, shuffle=True, collate_fn=collate_snippets)

    def _episodes(self, videos):
        pairs = evaluation_pairs(videos, repeats=2, max_pairs_per_task=100)
        return DataLoader(EvaluationDataset(videos, pairs), batch_size=4, collate_fn=collate_episodes)

    def val_dataloader(self):
        return self._episodes(self.heldout)

    def test_dataloader(self):
        return [self._episodes(self.heldout), self._episodes(self.unseen)]


def trainer(**kwargs):
    return L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, inference_mode=False, **kwargs,
    )


def test_classifier_trains_and_localizes_end_to_end(tmp_path):
    L.seed_everything(0)
    data = ColouredVideos()
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": None}, lr=1e-3)
    fit = trainer(max_steps=8, limit_val_batches=1, num_sanity_val_steps=0)
    fit.fit(model, datamodule=data)
    assert model.hparams.net["n_way"] == 4 and model.net.head.out_features == 4
    assert "val/miou" in fit.callback_metrics and "train/loss" in fit.callback_metrics
    results = trainer().test(model, datamodule=data)
    metrics = {k: v for r in results for k, v in r.items()}
    for name in ("same_task", "unseen_task"):
        for metric in ("miou", "acc", "f1@10", "f1@25", "f1@50", "map@50", "miou_smoothed", "acc_smoothed"):
            assert f"test/{metric}_{name}" in metrics and f"test/{metric}_{name}_std" in metrics
        # colours are easy: the nearest demo snippet is almost always of the right class
        assert metrics[f"test/miou_{name}"] > 0.8
    # the checkpoint holds the resolved head size and reloads with weights only
    path = tmp_path / "model.ckpt"
    fit.save_checkpoint(path)
    loaded = ClassifierLocalizer.load_from_checkpoint(path, weights_only=True)
    assert loaded.net.head.out_features == 4
    assert torch.equal(loaded.net.head.weight, model.net.head.weight)


def test_localizer_interface_matches_nearest_snippet():
    torch.manual_seed(0)
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": 4}, decoding="median", median_window=3)
    rng = np.random.default_rng(0)
    demo, target = coloured_video(0, [0, 1], rng), coloured_video(0, [0, 1], rng)
    support_x, query_x = demo.items().float() / 255, target.items().float() / 255
    support_y = torch.from_numpy(demo.labels)
    probs = model.localize(support_x, support_y, query_x)
    assert probs.shape == (len(target), 2) and torch.allclose(probs.sum(1), torch.ones(len(target)))
    expected, _ = nearest_snippet_labels(model.net.features(support_x), support_y, model.net.features(query_x), 2)
    assert torch.equal(model.label(probs), expected)
    smoothed = model.label(probs, smoothed=True)
    assert smoothed.shape == expected.shape and smoothed.dtype == torch.long


def test_feature_cache_gives_the_same_metrics():
    from lfo.metrics import ProtocolAggregator

    torch.manual_seed(0)
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": 4}).eval()
    batches = list(ColouredVideos().test_dataloader()[1])  # 3 videos, 6 ordered pairs, 2 repeats
    cached, uncached = ProtocolAggregator(), ProtocolAggregator()
    features, forwards = model.net.features, []
    model.net.features = lambda x: forwards.append(1) or features(x)
    with torch.no_grad():
        model._evaluate_batch(batches[0], ProtocolAggregator())
    assert len(model._feature_cache) == 0 and forwards  # outside an evaluation epoch nothing is kept
    forwards.clear()
    model.on_test_epoch_start()  # what a test starts with: the cache on
    with torch.no_grad():
        for batch in batches:
            model._evaluate_batch(batch, cached)
        assert len(forwards) == len(model._feature_cache) == 3  # one forward per video, not per episode side
        for batch in batches:
            anonymous = {k: v for k, v in batch.items() if k not in ("support_video", "query_video")}
            model._evaluate_batch(anonymous, uncached)
    assert np.allclose(cached.as_rows(), uncached.as_rows())


def test_same_module_serves_feature_sequences_with_a_gru():
    """The ActivityNet "RNN classifier": one batch = one labelled sequence of 500-d features."""
    from lfo.data.episodes import ItemSequence
    from lfo.metrics import ProtocolAggregator

    torch.manual_seed(0)
    model = ClassifierLocalizer({"name": "gru", "input_dim": 500, "n_way": 6})
    loss = model.training_step({"x": torch.randn(30, 500), "y": torch.randint(0, 6, (30,))}, 0)
    loss.backward()
    assert loss.ndim == 0 and model.net.head.weight.grad is not None
    rng = np.random.default_rng(0)
    sequences = [ItemSequence(torch.randn(n, 500), np.repeat(rng.permutation(3), n // 3), task_id=0) for n in (9, 12)]
    batch = collate_episodes([EvaluationDataset(sequences, evaluation_pairs(sequences, repeats=1))[i] for i in range(2)])
    aggregator = ProtocolAggregator()
    with torch.no_grad():
        model._evaluate_batch(batch, aggregator)
    assert len(aggregator) == 2 and 0.0 <= aggregator.compute()["miou"][0] <= 1.0


def test_classifier_refuses_episode_batches():
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": 2})
    with pytest.raises(ValueError, match="train_sampling=snippets"):
        model.training_step({"support_x": torch.zeros(1)}, 0)


def test_cnn3d_scales_uint8_frames_like_unit_floats():
    from lfo.models.components.cnn3d import Cnn3d

    torch.manual_seed(0)
    net = Cnn3d(n_way=2)
    frames = torch.randint(0, 256, (3, 3, 16, 64, 64), dtype=torch.uint8)
    assert torch.allclose(net(frames), net(frames.float() / 255.0), atol=1e-6)


def test_group_norm_makes_a_snippets_features_independent_of_its_batch():
    from lfo.models.components.cnn3d import Cnn3d

    torch.manual_seed(0)
    x = torch.rand(4, 3, 16, 64, 64)
    group, batch = Cnn3d(n_way=2, norm="group"), Cnn3d(n_way=2, norm="batch")
    assert torch.allclose(group.features(x)[:1], group.features(x[:1]), atol=1e-5)
    # the original's batch statistics couple the snippets of a batch
    assert not torch.allclose(batch.features(x[:2])[:1], batch.features(x[:1]), atol=1e-5)
    with pytest.raises(ValueError, match="model.net.norm"):
        Cnn3d(n_way=2, norm="layer")
