"""One-shot activity localization meta-learned with MAML (learn2learn) or Reptile.

An episode is one demo video (support, labelled) and one target video (query) of the same task;
the meta-batch is the batch's B episodes (docs/architecture.md). The network maps the snippets of
ONE video to `(N, K)` logits, so the same module serves the reacher 3D CNN and the ActivityNet GRU.

- MAML (`algorithm="maml"`): clone, `inner_steps` full-batch SGD steps (lr `inner_lr`) on the demo,
  softmax cross-entropy of the adapted clone on the target; the mean over the meta-batch is
  back-propagated through the inner loop (second order unless `first_order`). With
  `inner_params="head"` only the head adapts, on the backbone's features (ANIL): ~5x cheaper.
- Reptile (`algorithm="reptile"`): an independent copy is trained for `inner_steps` steps on the
  whole episode (demo and target, each video its own forward); the outer gradient is
  theta - mean(theta_adapted) (`lfo.meta.reptile_meta_loss`).
- Both use Lightning's automatic optimization: `training_step` returns the loss and the outer
  optimizer (Adam, `lr`) applies it, so gradient clipping, accumulation and DDP work unchanged.
- Validation and test adapt on the demo only (MAML: the same SGD steps, first order since no
  outer gradient is needed; Reptile: the inner optimizer on the demo), then label the target.
- BatchNorm always uses the statistics of the current video (the original's choice: the demo
  batch while adapting, the target batch when labelling, also at evaluation), see
  `_batch_statistics`. Running statistics, where a network keeps them, are never used.
- Padding (mask False) is dropped before any forward, so it never enters BatchNorm statistics
  or a GRU's sequence; labels -1 ("none of the above") are ignored by the losses.

Target labels: argmax, or -1 where every class probability is below `none_threshold`; the
"smoothed" metrics decode the probabilities over time first (`lfo.decoding`, `decoding`).
"""

from __future__ import annotations

import contextlib

import learn2learn as l2l
import lightning as L
import numpy as np
import torch
from torch import nn

from lfo import decoding as temporal
from lfo.meta import REPTILE_INNER_OPTIMIZERS, maml_adapt, masked_cross_entropy, reptile_adapt, reptile_meta_loss
from lfo.metrics import ProtocolAggregator, pair_metrics
from lfo.models.checkpoints import NetFromSpec
from lfo.models.classifier_module import to_primitive

ALGORITHMS = ("maml", "reptile")
INNER_PARAMS = ("all", "head")


@contextlib.contextmanager
def _batch_statistics(net: nn.Module):
    """BatchNorm layers normalise with the statistics of the current batch, in any mode."""
    norms = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    modes = [m.training for m in norms]
    for m in norms:
        m.train()
    try:
        yield
    finally:
        for m, mode in zip(norms, modes):
            m.train(mode)


def _autograd_ready(t: torch.Tensor) -> torch.Tensor:
    # a batch moved to the device under inference_mode is an inference tensor; autograd rejects it,
    # and only a clone made outside inference mode is a normal tensor
    if not t.is_inference():
        return t
    with torch.inference_mode(False):
        return t.clone()


class MetaLocalizer(NetFromSpec, L.LightningModule):
    """Args:
        net: `build_net` spec; `n_way: null` = the datamodule's `n_way` (goals per task).
        algorithm: "maml" | "reptile".
        inner_lr, inner_steps: the inner loop (MAML: SGD; Reptile: `reptile_inner_optimizer`).
        first_order: MAML without second derivatives (Reptile is first order by construction).
        inner_params: "all" (the original) or "head": MAML adapts only the head on the backbone's
            features (ANIL, Raghu et al. 2020); the outer step still trains every weight, and the
            inner loop no longer back-propagates through the backbone (much cheaper). MAML only.
        eval_inner_steps: adaptation steps on the demo at validation/test (null: `inner_steps`).
        lr, weight_decay: the outer Adam.
        none_threshold: null = off; else a target snippet whose max class probability is below it
            is labelled -1 ("none of the above").
        init_from: a checkpoint whose weights start meta-training (head excluded).
        decoding, switch_penalty, median_window: the temporal decoding of the smoothed metrics.
    """

    # the datamodule's count that sizes the head when model.net.n_way is null
    n_way_attribute = "n_way"

    def __init__(
        self,
        net: dict,
        algorithm: str = "maml",
        inner_lr: float = 0.005,
        inner_steps: int = 3,
        first_order: bool = False,
        inner_params: str = "all",
        eval_inner_steps: int | None = None,
        reptile_inner_optimizer: str = "sgd",
        lr: float = 1e-4,
        weight_decay: float = 0.0,
        none_threshold: float | None = None,
        init_from: str | None = None,
        decoding: str = "viterbi",
        switch_penalty: float = 2.0,
        median_window: int = 5,
    ):
        super().__init__()
        # Hydra hands over DictConfigs; hyper-parameters must stay plain (weights_only checkpoints)
        net = dict(to_primitive(net))
        if algorithm not in ALGORITHMS:
            raise ValueError(f"model.algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
        if reptile_inner_optimizer not in REPTILE_INNER_OPTIMIZERS:
            raise ValueError(
                f"model.reptile_inner_optimizer must be one of {REPTILE_INNER_OPTIMIZERS}, got {reptile_inner_optimizer!r}"
            )
        if inner_params not in INNER_PARAMS or (inner_params == "head" and algorithm != "maml"):
            raise ValueError(f"model.inner_params must be one of {INNER_PARAMS} ('head' with MAML only), got {inner_params!r}")
        if decoding not in temporal.DECODING_METHODS:
            raise ValueError(f"model.decoding must be one of {temporal.DECODING_METHODS}, got {decoding!r}")
        if inner_steps < 1 or (eval_inner_steps is not None and eval_inner_steps < 1):
            raise ValueError(f"model.inner_steps / eval_inner_steps must be >= 1, got {inner_steps} / {eval_inner_steps}")
        if none_threshold is not None and not 0.0 < none_threshold < 1.0:
            raise ValueError(f"model.none_threshold must lie in (0, 1) or be null, got {none_threshold}")
        self.save_hyperparameters()
        self.net: nn.Module | None = None
        if net.get("n_way") is not None:
            self._build_net(net)
        self._test_aggregators: dict[str, ProtocolAggregator] = {}
        self._none_counts: dict[str, np.ndarray] = {}
        # per test set: (query probabilities, query labels) of every pair, for the threshold sweep
        self.test_predictions: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # the weights are in this checkpoint: loading it must not need the init_from file again
        hparams = checkpoint.get("hyper_parameters")
        if hparams is not None and hparams.get("init_from"):
            checkpoint["lfo_initialized_from"] = hparams["init_from"]
            hparams["init_from"] = None

    @property
    def n_way(self) -> int:
        return int(self.hparams.net["n_way"])

    # ------------------------------------------------------------------------------------------
    # episodes

    def _episodes(self, batch: dict):
        """Yield (support_x, support_y, query_x, query_y) of each episode, padding removed."""
        n_way = int(batch["n_way"])
        if n_way != self.n_way:
            raise ValueError(f"the batch has n_way={n_way} but model.net.n_way={self.n_way}: set them equal")
        for i in range(batch["support_x"].shape[0]):
            s_mask, q_mask = batch["support_mask"][i], batch["query_mask"][i]
            yield (
                _autograd_ready(batch["support_x"][i][s_mask]),
                _autograd_ready(batch["support_y"][i][s_mask]),
                _autograd_ready(batch["query_x"][i][q_mask]),
                _autograd_ready(batch["query_y"][i][q_mask]),
            )

    def _maml(self) -> l2l.algorithms.MAML:
        # a fresh wrapper per call keeps the state_dict keys "net.*" for both algorithms
        adapted_part = self.net.head if self.hparams.inner_params == "head" else self.net
        return l2l.algorithms.MAML(adapted_part, lr=self.hparams.inner_lr, first_order=self.hparams.first_order)

    def _inner_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """What the adapted part sees: the snippets, or their features when only the head adapts."""
        return self.net.features(x) if self.hparams.inner_params == "head" else x

    def adapt(self, support_x: torch.Tensor, support_y: torch.Tensor) -> nn.Module:
        """A copy of the network adapted to one demo (evaluation: no outer gradient kept)."""
        steps = self.hparams.eval_inner_steps or self.hparams.inner_steps
        with torch.inference_mode(False), _batch_statistics(self.net):
            if self.hparams.algorithm == "maml" and self.hparams.inner_params == "head":
                with torch.no_grad():
                    features = self.net.features(support_x)
                head, _ = maml_adapt(self._maml(), features, support_y, None, steps, first_order=True)
                # the nets' contract: forward(x) == head(features(x)), features == backbone
                adapted = nn.Sequential(self.net.backbone, head)
            elif self.hparams.algorithm == "maml":
                adapted, _ = maml_adapt(self._maml(), support_x, support_y, None, steps, first_order=True)
            else:
                adapted, _ = reptile_adapt(
                    self.net,
                    [(support_x, support_y, None)],
                    steps,
                    self.hparams.inner_lr,
                    self.hparams.reptile_inner_optimizer,
                )
        return adapted

    @torch.no_grad()
    def class_probabilities(self, adapted: nn.Module, query_x: torch.Tensor) -> torch.Tensor:
        """(N, K) softmax of the adapted network on one target video."""
        with _batch_statistics(adapted):
            return adapted(query_x).softmax(dim=-1)

    def localize(self, support_x, support_y, query_x, n_way: int | None = None) -> torch.Tensor:
        """One-shot localization of one unpadded episode: adapt on the demo, return the target's
        (Nq, K) class probabilities, exactly as validation and test compute them.

        A class the demo never shows is no answer (`lfo.decoding.hold_out_class` episodes): its
        probability is zeroed, not renormalised, so mass on it pushes a snippet towards "none".
        """
        if n_way is not None and int(n_way) != self.n_way:
            raise ValueError(f"the episode has n_way={int(n_way)} but model.net.n_way={self.n_way}: set them equal")
        support_x, support_y, query_x = (_autograd_ready(t) for t in (support_x, support_y, query_x))
        probs = self.class_probabilities(self.adapt(support_x, support_y), query_x)
        shown = torch.zeros(self.n_way, dtype=torch.bool, device=probs.device)
        shown[support_y[support_y >= 0]] = True
        return probs * shown

    def label(self, probs: torch.Tensor, smoothed: bool = False) -> torch.Tensor:
        """Target labels from probabilities: argmax (or the decoding), -1 below `none_threshold`."""
        method = self.hparams.decoding if smoothed else "argmax"
        return temporal.decode(
            probs,
            method,
            switch_penalty=self.hparams.switch_penalty,
            median_window=self.hparams.median_window,
            none_threshold=self.hparams.none_threshold,
        )

    # ------------------------------------------------------------------------------------------
    # training

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        if self.hparams.algorithm == "maml":
            loss, query_loss, support_loss = self._maml_meta_loss(batch)
        else:
            loss, query_loss, support_loss = self._reptile_meta_loss(batch)
        batch_size = batch["support_x"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=batch_size)
        self.log("train/query_loss", query_loss, prog_bar=True, batch_size=batch_size)
        self.log("train/support_loss", support_loss, batch_size=batch_size)
        return loss

    def _maml_meta_loss(self, batch):
        """Mean over the episodes of the adapted network's target loss (the MAML objective)."""
        maml = self._maml()
        query_losses, support_losses = [], []
        with _batch_statistics(self.net):
            for support_x, support_y, query_x, query_y in self._episodes(batch):
                support_in, query_in = self._inner_inputs(support_x), self._inner_inputs(query_x)
                learner, support_loss = maml_adapt(maml, support_in, support_y, None, self.hparams.inner_steps)
                query_losses.append(masked_cross_entropy(learner(query_in), query_y))
                support_losses.append(support_loss)
        loss = torch.stack(query_losses).mean()
        return loss, loss.detach(), torch.stack(support_losses).mean()

    def _reptile_meta_loss(self, batch):
        """Reptile surrogate; query_loss is the target loss after training on the episode (in-sample),
        support_loss the episode loss before it."""
        adapted_nets, query_losses, episode_losses = [], [], []
        with _batch_statistics(self.net):
            for support_x, support_y, query_x, query_y in self._episodes(batch):
                episode = [(support_x, support_y, None), (query_x, query_y, None)]
                adapted, episode_loss = reptile_adapt(
                    self.net,
                    episode,
                    self.hparams.inner_steps,
                    self.hparams.inner_lr,
                    self.hparams.reptile_inner_optimizer,
                )
                with torch.no_grad():
                    query_losses.append(masked_cross_entropy(adapted(query_x), query_y))
                adapted_nets.append(adapted)
                episode_losses.append(episode_loss)
        loss = reptile_meta_loss(self.net, adapted_nets)
        return loss, torch.stack(query_losses).mean(), torch.stack(episode_losses).mean()

    def configure_optimizers(self):
        return torch.optim.Adam(self.net.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    # ------------------------------------------------------------------------------------------
    # evaluation

    def _evaluate_episode(self, support_x, support_y, query_x, query_y):
        probs = self.localize(support_x, support_y, query_x)
        # cross-entropy from the probabilities: log-probabilities are valid logits
        query_loss = masked_cross_entropy(probs.clamp_min(1e-12).log(), query_y)
        target = query_y.cpu().numpy()
        confidence = probs.max(dim=-1).values.cpu().numpy()
        pred = self.label(probs).cpu().numpy()
        raw = pair_metrics(pred, target, confidence)
        smoothed = pair_metrics(self.label(probs, smoothed=True).cpu().numpy(), target, confidence)
        return probs, pred, query_loss, raw, smoothed

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        mious, accs, smoothed_mious, losses = [], [], [], []
        for support_x, support_y, query_x, query_y in self._episodes(batch):
            _, _, query_loss, raw, smoothed = self._evaluate_episode(support_x, support_y, query_x, query_y)
            mious.append(raw["miou"])
            accs.append(raw["acc"])
            smoothed_mious.append(smoothed["miou"])
            losses.append(query_loss.item())
        # epoch means over the pairs (batch-size weighted), averaged over processes under DDP
        options = dict(batch_size=len(mious), sync_dist=True)
        self.log("val/miou", float(np.mean(mious)), prog_bar=True, **options)
        self.log("val/acc", float(np.mean(accs)), **options)
        self.log("val/miou_smoothed", float(np.mean(smoothed_mious)), **options)
        self.log("val/query_loss", float(np.mean(losses)), **options)

    def _test_set_name(self, dataloader_idx: int) -> str:
        names = getattr(self.trainer.datamodule, "test_set_names", None) if self.trainer.datamodule else None
        if names:
            return names[dataloader_idx]
        return "" if dataloader_idx == 0 else str(dataloader_idx)

    def on_test_epoch_start(self) -> None:
        self._test_aggregators, self._none_counts, self.test_predictions = {}, {}, {}

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        name = self._test_set_name(dataloader_idx)
        aggregator = self._test_aggregators.setdefault(name, ProtocolAggregator())
        none_counts = self._none_counts.setdefault(name, np.zeros(3, dtype=np.int64))
        repeats = batch["repeat"].tolist()
        for repeat, (support_x, support_y, query_x, query_y) in zip(repeats, self._episodes(batch)):
            probs, pred, _, raw, smoothed = self._evaluate_episode(support_x, support_y, query_x, query_y)
            record = dict(raw)
            record.update({f"{key}_smoothed": value for key, value in smoothed.items()})
            aggregator.add(repeat, record)
            target = query_y.cpu().numpy()
            none_counts += temporal.none_counts(pred, target)
            self.test_predictions.setdefault(name, []).append((probs.cpu().numpy(), target))

    def on_test_epoch_end(self) -> None:
        for name, aggregator in self._test_aggregators.items():
            rows = np.concatenate(self._from_every_process(aggregator.as_rows()))
            aggregator = ProtocolAggregator.from_rows(rows, aggregator.names())
            for metric, (mean, std) in aggregator.compute().items():
                key = f"test/{metric}_{name}" if name else f"test/{metric}"
                self.log(key, mean, sync_dist=False)
                self.log(f"{key}_std", std, sync_dist=False)
            if self.hparams.none_threshold is not None:
                precision, recall = temporal.precision_recall(*np.sum(self._from_every_process(self._none_counts[name]), axis=0))
                suffix = f"_{name}" if name else ""
                self.log(f"test/none_precision{suffix}", precision, sync_dist=False)
                self.log(f"test/none_recall{suffix}", recall, sync_dist=False)

    def _from_every_process(self, value) -> list:
        """[value] of each process under DDP (so every rank logs the same protocol numbers)."""
        if self.trainer.world_size <= 1 or not torch.distributed.is_initialized():
            return [value]
        gathered = [None] * self.trainer.world_size
        torch.distributed.all_gather_object(gathered, value)
        return gathered

    def none_threshold_sweep(self, set_name: str, thresholds) -> list[dict]:
        """Precision/recall of "none" and mIoU on the last test run's pairs of `set_name`, per threshold."""
        if set_name not in self.test_predictions:
            raise KeyError(f"no test predictions for set {set_name!r}; have {sorted(self.test_predictions)}")
        return temporal.none_threshold_sweep(self.test_predictions[set_name], thresholds)
