"""The classifier baseline of Table I (REFERENCE §3, paper §V).

Training: a plain classifier over all meta-train classes (global ids re-indexed 0..C-1), on
``{"x", "y"}`` batches (``data.train_sampling: snippets``). Localization (validation/test): the
head is ignored; each target snippet takes the label of the nearest demo snippet in the feature
space (Euclidean), per episode of the batch contract in docs/architecture.md.

Generic over the net (``build_net`` spec): the 3D CNN on reacher snippets, or the GRU on
ActivityNet feature sequences (the "RNN classifier"), which reads one batch as one sequence.

Localizer interface (docs/architecture.md), as MetaLocalizer's: ``adapt(demo snippets, labels)``
keeps the demo's features (:class:`NearestDemoSnippet`; nothing is trained), and
``class_probabilities(adapted, target snippets)`` gives ``softmax(-distance to the nearest demo
snippet of each class)``, whose argmax is the nearest snippet's label; ``localize`` does both.
``label(probs, smoothed=True)`` decodes them over time (``lfo.decoding``), the "smoothed" metrics;
the switch penalty is then in units of feature distance. So a classifier checkpoint serves
wherever a localizer is asked for (``data.localizer_ckpt`` of reward learning).
"""

from __future__ import annotations

from typing import Any, Mapping

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf

from lfo import decoding as temporal
from lfo.data.episodes import local_labels
from lfo.errors import LfoInputError
from lfo.metrics import ProtocolAggregator, pair_metrics, raw_and_smoothed_metrics
from lfo.models.checkpoints import NetFromSpec
from lfo.models.feature_cache import VideoFeatureCache, episode_video_keys
from lfo.runs import from_every_process, loader_name


def nearest_snippet_labels(
    support_features: torch.Tensor, support_labels: torch.Tensor, query_features: torch.Tensor, n_way: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Label each query item by its nearest support item (Euclidean).

    Returns ``labels (Nq,)`` and ``scores (Nq, n_way)``: minus the distance to the nearest support
    item of each class (``-inf`` for a class the demo lacks), so ``labels == scores.argmax(1)``
    and ``scores.softmax(1)`` serves as a class probability. Support labels < 0 are ignored.
    """
    valid = support_labels >= 0
    if not bool(valid.any()):
        raise ValueError("nearest-snippet labelling needs at least one labelled demo snippet")
    distances = torch.cdist(query_features.unsqueeze(0), support_features[valid].unsqueeze(0)).squeeze(0)
    of_class = support_labels[valid].unsqueeze(0) == torch.arange(n_way, device=support_labels.device).unsqueeze(1)
    per_class = distances.unsqueeze(1).masked_fill(~of_class.unsqueeze(0), float("inf"))  # (Nq, K, Ns)
    scores = -per_class.amin(dim=-1)
    return scores.argmax(dim=1), scores


def nearest_snippet_pair_metrics(pair, videos, features: list[torch.Tensor]) -> dict[str, float]:
    """:func:`lfo.metrics.pair_metrics` of one evaluation pair (``lfo.data.episodes.EvaluationPair``),
    scored as the classifier column is: each target snippet takes its nearest demo snippet's label.
    ``features[v]`` holds video ``v``'s ``(N, D)`` snippet features; ``videos[v].labels`` its global labels."""
    support_features, query_features = features[pair.demo], features[pair.target]
    support_y = torch.as_tensor(local_labels(videos[pair.demo].labels, pair.class_order), device=support_features.device)
    pred, _ = nearest_snippet_labels(support_features, support_y, query_features, len(pair.class_order))
    return pair_metrics(pred.cpu().numpy(), local_labels(videos[pair.target].labels, pair.class_order))


class NearestDemoSnippet(torch.nn.Module):
    """The classifier "adapted" to one demo: ``forward(target snippets)`` gives the ``(Nq, n_way)``
    scores of :func:`nearest_snippet_labels` against the demo's snippet features."""

    def __init__(self, net: torch.nn.Module, support_features: torch.Tensor, support_labels: torch.Tensor, n_way: int):
        super().__init__()
        self.net = net
        self.register_buffer("support_features", support_features)
        self.register_buffer("support_labels", support_labels)
        self.n_way = n_way

    def forward(self, query_x: torch.Tensor) -> torch.Tensor:
        _, scores = nearest_snippet_labels(self.support_features, self.support_labels, self.net.features(query_x), self.n_way)
        return scores


def to_primitive(value: Any) -> Any:
    """DictConfig (as Hydra passes nested config) -> plain containers, for primitive hparams."""
    if isinstance(value, DictConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


class ClassifierLocalizer(NetFromSpec, L.LightningModule):
    """Args:
        net: ``build_net`` spec; ``n_way: null`` = the datamodule's ``n_train_classes``.
        lr: Adam learning rate (the original: 1e-4).
        weight_decay: L2 coefficient; Adam's coupled weight decay adds ``wd * w`` to the gradient,
            i.e. the loss ``+ wd / 2 * ||w||^2`` (TensorFlow's ``wd * l2_loss``, the original).
        init_from: a checkpoint to take the weights from (head excluded), not the training state.
        decoding, switch_penalty, median_window: the temporal decoding of the smoothed metrics.
    """

    # the datamodule's count that sizes the head when model.net.n_way is null
    n_way_attribute = "n_train_classes"
    # the localizer interface: nearest-snippet labelling takes a demo of any number of steps
    max_demo_steps = None

    def __init__(
        self,
        net: Mapping[str, Any],
        lr: float = 1e-4,
        weight_decay: float = 0.01,
        init_from: str | None = None,
        decoding: str = "viterbi",
        switch_penalty: float = 2.0,
        median_window: int = 5,
    ):
        super().__init__()
        net = dict(to_primitive(net))
        if lr <= 0 or weight_decay < 0:
            raise LfoInputError(f"model.lr must be > 0 and model.weight_decay >= 0, got {lr} and {weight_decay}")
        if decoding not in temporal.DECODING_METHODS:
            raise LfoInputError(f"model.decoding: expected one of {temporal.DECODING_METHODS}, got {decoding!r}")
        temporal.check_smoothing_settings(switch_penalty, median_window)
        self.save_hyperparameters()
        self.net: torch.nn.Module | None = None
        if net.get("n_way") is not None:
            self._build_net(net)
        self._aggregators: dict[str, ProtocolAggregator] = {}
        # during an evaluation epoch: (set, video) -> features (the weights do not change)
        self._feature_cache = VideoFeatureCache()

    def configure_optimizers(self):
        return torch.optim.Adam(self.net.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    # ------------------------------------------------------------------------------------------
    # training: plain classification over the global classes

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        if "x" not in batch:
            raise LfoInputError("ClassifierLocalizer trains on snippet batches {'x', 'y'}: set data.train_sampling=snippets")
        logits = self.net(batch["x"])
        loss = F.cross_entropy(logits, batch["y"], ignore_index=-1)
        labelled = batch["y"] >= 0
        accuracy = (logits.argmax(1) == batch["y"])[labelled].float().mean()
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["y"]))
        self.log("train/acc", accuracy, batch_size=len(batch["y"]))
        return loss

    # ------------------------------------------------------------------------------------------
    # localization by nearest demo snippet

    @torch.no_grad()
    def adapt(self, support_x: torch.Tensor, support_y: torch.Tensor, n_way: int | None = None) -> NearestDemoSnippet:
        """The demo's snippet features, for nearest-snippet labelling of ``n_way`` classes (default:
        the demo's largest label + 1). The demo is one batch, as in evaluation."""
        n_way = int(support_y.max()) + 1 if n_way is None else int(n_way)
        return NearestDemoSnippet(self.net, self.net.features(support_x), support_y, n_way)

    @torch.no_grad()
    def class_probabilities(self, adapted: NearestDemoSnippet, query_x: torch.Tensor) -> torch.Tensor:
        """``(Nq, K)`` softmax of minus the distance to the nearest demo snippet of each class."""
        return adapted(query_x).softmax(dim=1)

    def localize(self, support_x, support_y, query_x, n_way: int | None = None) -> torch.Tensor:
        """One unpadded episode -> the target's ``(Nq, K)`` class probabilities."""
        return self.class_probabilities(self.adapt(support_x, support_y, n_way), query_x)

    def label(self, probs: torch.Tensor, smoothed: bool = False, method: str | None = None) -> torch.Tensor:
        """``(Nq,)`` labels: argmax (the nearest demo snippet's label) or the temporal decoding
        (``model.decoding``; ``method`` names another of ``lfo.decoding.DECODING_METHODS``)."""
        method = method or (self.hparams.decoding if smoothed else "argmax")
        hp = self.hparams
        return temporal.decode(probs, method, switch_penalty=hp.switch_penalty, median_window=hp.median_window)

    def _evaluate_batch(self, batch: dict, aggregator: ProtocolAggregator, dataloader_idx: int = 0) -> None:
        for b, (support_video, query_video) in enumerate(episode_video_keys(batch, dataloader_idx)):
            support, query = batch["support_mask"][b], batch["query_mask"][b]
            # only the real items: padding would enter BatchNorm's batch statistics
            support_x, query_x = batch["support_x"][b][support], batch["query_x"][b][query]
            support_features = self._feature_cache.get(support_video, lambda: self.net.features(support_x))
            query_features = self._feature_cache.get(query_video, lambda: self.net.features(query_x))
            _, scores = nearest_snippet_labels(support_features, batch["support_y"][b][support], query_features, batch["n_way"])
            probs = scores.softmax(dim=1)
            target = batch["query_y"][b][query].cpu().numpy()
            confidence = probs.amax(dim=1).cpu().numpy()
            record = raw_and_smoothed_metrics(
                self.label(probs).cpu().numpy(), self.label(probs, smoothed=True).cpu().numpy(), target, confidence
            )
            aggregator.add(int(batch["repeat"][b]), record)

    def _gathered(self, aggregator: ProtocolAggregator) -> ProtocolAggregator:
        """Every process's pairs (DDP), so that each rank logs the same protocol numbers."""
        rows = from_every_process(self.trainer, aggregator.as_rows())
        return ProtocolAggregator.from_rows(np.concatenate(rows), aggregator.names())

    def on_validation_epoch_start(self) -> None:
        self._aggregators = {}
        self._feature_cache.start()

    @torch.no_grad()
    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        # one aggregator per validation set (val, val_unseen): their metrics carry its prefix
        prefix = loader_name(self.trainer, dataloader_idx, "val_set_names", "val")
        self._evaluate_batch(batch, self._aggregators.setdefault(prefix, ProtocolAggregator()), dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self._feature_cache.stop()
        for prefix, aggregator in self._aggregators.items():
            results = self._gathered(aggregator).compute()
            if results:
                self.log(f"{prefix}/miou", results["miou"][0], prog_bar=prefix == "val")
                self.log(f"{prefix}/acc", results["acc"][0])
                self.log(f"{prefix}/miou_smoothed", results["miou_smoothed"][0])

    def on_test_epoch_start(self) -> None:
        self._aggregators = {}
        self._feature_cache.start()

    @torch.no_grad()
    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        aggregator = self._aggregators.setdefault(loader_name(self.trainer, dataloader_idx, "test_set_names"), ProtocolAggregator())
        self._evaluate_batch(batch, aggregator, dataloader_idx)

    def on_test_epoch_end(self) -> None:
        self._feature_cache.stop()
        for name, aggregator in self._aggregators.items():
            for metric, (mean, std) in self._gathered(aggregator).compute().items():
                key = f"test/{metric}_{name}" if name else f"test/{metric}"
                self.log(key, mean)
                self.log(f"{key}_std", std)
