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
- With `inner_params="head"`, an evaluation (a validation epoch; a test, its choices included)
  computes each video's backbone features once per view and reuses them in every pair the video
  is in (`_features`): the backbone does not adapt, and a video's batch statistics are its own.

Target labels: argmax, or -1 where every class probability is below `none_threshold`; the
"smoothed" metrics decode the probabilities over time first (`lfo.decoding`, `decoding`).

Chosen on validation, never on a test set (`on_test_start`, before the first test batch, with
the weights being tested): `none_threshold="auto"` takes the threshold of best mIoU ("none" a class; ties: "none" F1) over
`none_threshold_grid` on the datamodule's `none_val_dataloader()` episodes; `switch_penalty="auto"`
takes the Viterbi penalty of best smoothed mIoU over `switch_penalty_grid` on `val_dataloader()`;
`decoding="auto"` then takes the decoding of best smoothed mIoU over `decoding_grid` on the same
episodes. `eval_symmetries="auto"` is chosen first, by mean snippet mIoU over `eval_symmetries_grid`
on those episodes (ties: fewer views), and the other choices use it. Where `val_dataloader()` is
several loaders (the reacher's `val` and `val_unseen`), these choices use the first only, as
checkpoint selection does (`val/miou`); the others are for reading. Until then (during fit)
"auto" means no none threshold, a penalty of 2.0, Viterbi and one view. Test sets whose
ground truth has -1 also get a threshold sweep over `none_threshold_grid` (`none_sweeps`).
"""

from __future__ import annotations

import contextlib
import logging

import learn2learn as l2l
import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import move_data_to_device
from torch import nn

from lfo import decoding as temporal
from lfo.data.episodes import N_SYMMETRIES, dihedral
from lfo.errors import LfoInputError
from lfo.meta import REPTILE_INNER_OPTIMIZERS, maml_adapt, masked_cross_entropy, reptile_adapt, reptile_meta_loss
from lfo.metrics import ProtocolAggregator, raw_and_smoothed_metrics, snippet_miou
from lfo.models.checkpoints import NetFromSpec
from lfo.models.classifier_module import to_primitive
from lfo.models.feature_cache import VideoFeatureCache, episode_video_keys
from lfo.runs import from_every_process, loader_name

log = logging.getLogger(__name__)

ALGORITHMS = ("maml", "reptile")
INNER_PARAMS = ("all", "head")
AUTO = "auto"
# the Viterbi switch penalty and the decoding while "auto" has not been chosen yet (validation
# during fit; the decoding: Viterbi when decoding_grid has it, else the grid's first)
PROVISIONAL_SWITCH_PENALTY = 2.0
PROVISIONAL_DECODING = "viterbi"
# the networks whose inputs are square images, which eval_symmetries can turn
IMAGE_NETS = ("cnn3d",)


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


def _is_view_count(value) -> bool:
    """A valid model.eval_symmetries number: 1 .. N_SYMMETRIES views."""
    return not isinstance(value, bool) and isinstance(value, int) and 1 <= value <= N_SYMMETRIES


class SymmetryEnsemble(nn.Module):
    """Copies of a network adapted on the demo turned by symmetry k = 0, 1, ... of the image plane
    (`dihedral`). A target is turned alike for each copy; the output is the log of the mean of
    their softmax, so its softmax is the ensemble's probabilities (`class_probabilities`).

    Demo and target are turned alike, a choice: training turns every video by its own random
    symmetry. Each copy sees one orientation per batch, as BatchNorm does in training."""

    def __init__(self, views: list[nn.Module]):
        super().__init__()
        self.views = nn.ModuleList(views)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.combine([view(dihedral(x, k)) for k, view in enumerate(self.views)])

    @staticmethod
    def combine(view_logits: list[torch.Tensor]) -> torch.Tensor:
        """The log of the mean of the views' softmax."""
        probs = torch.stack([logits.softmax(dim=-1) for logits in view_logits]).mean(dim=0)
        return probs.clamp_min(1e-12).log()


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
        eval_symmetries: 1 (the original), or up to 8 (beyond the paper): every adaptation
            (validation, test, `lfo.localize`, localized clips) adapts once per symmetry of the
            image plane (`lfo.data.episodes.dihedral`, k = 0 .. n - 1), demo and target turned
            alike, and averages the target's probabilities (`SymmetryEnsemble`). Image networks
            only; costs n times the evaluation. "auto": chosen on validation from
            `eval_symmetries_grid` (module docstring); one view until then.
        lr, weight_decay: the outer Adam.
        none_threshold: null = off; else a target snippet whose max class probability is below it
            is labelled -1 ("none of the above"); "auto": chosen on validation (module docstring).
        none_threshold_grid: the thresholds "auto" chooses from, and of every test sweep.
        init_from: a checkpoint whose weights start meta-training (head excluded).
        decoding, switch_penalty, median_window: the temporal decoding of the smoothed metrics;
            switch_penalty "auto": chosen on validation from `switch_penalty_grid`; decoding
            "auto": chosen on validation from `decoding_grid`.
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
        eval_symmetries: int | str = 1,
        reptile_inner_optimizer: str = "sgd",
        lr: float = 1e-4,
        weight_decay: float = 0.0,
        none_threshold: float | str | None = None,
        init_from: str | None = None,
        decoding: str = "viterbi",
        switch_penalty: float | str = AUTO,
        median_window: int = 5,
        none_threshold_grid: tuple[float, ...] = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99),
        switch_penalty_grid: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0),
        decoding_grid: tuple[str, ...] = ("viterbi", "median", "segments"),
        eval_symmetries_grid: tuple[int, ...] = (1, N_SYMMETRIES),
    ):
        super().__init__()
        # Hydra hands over DictConfigs; hyper-parameters must stay plain (weights_only checkpoints)
        net = dict(to_primitive(net))
        none_threshold_grid = [float(t) for t in to_primitive(none_threshold_grid)]
        switch_penalty_grid = [float(p) for p in to_primitive(switch_penalty_grid)]
        decoding_grid = [str(m) for m in to_primitive(decoding_grid)]
        eval_symmetries_grid = list(to_primitive(eval_symmetries_grid))
        if algorithm not in ALGORITHMS:
            raise LfoInputError(f"model.algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
        if reptile_inner_optimizer not in REPTILE_INNER_OPTIMIZERS:
            raise LfoInputError(
                f"model.reptile_inner_optimizer must be one of {REPTILE_INNER_OPTIMIZERS}, got {reptile_inner_optimizer!r}"
            )
        if inner_params not in INNER_PARAMS or (inner_params == "head" and algorithm != "maml"):
            raise LfoInputError(f"model.inner_params must be one of {INNER_PARAMS} ('head' with MAML only), got {inner_params!r}")
        if decoding not in (*temporal.DECODING_METHODS, AUTO):
            raise LfoInputError(f"model.decoding must be one of {temporal.DECODING_METHODS} or 'auto', got {decoding!r}")
        if not decoding_grid or not set(decoding_grid) <= set(temporal.DECODING_METHODS) or len(set(decoding_grid)) < len(decoding_grid):
            raise LfoInputError(
                f"model.decoding_grid must be a non-empty list of distinct methods of {temporal.DECODING_METHODS}, got {decoding_grid}"
            )
        if inner_steps < 1 or (eval_inner_steps is not None and eval_inner_steps < 1):
            raise LfoInputError(f"model.inner_steps / eval_inner_steps must be >= 1, got {inner_steps} / {eval_inner_steps}")
        if not (_is_view_count(eval_symmetries) or eval_symmetries == AUTO):
            raise LfoInputError(f"model.eval_symmetries must be an integer in 1..{N_SYMMETRIES} or 'auto', got {eval_symmetries!r}")
        if not eval_symmetries_grid or not all(_is_view_count(v) for v in eval_symmetries_grid) \
                or len(set(eval_symmetries_grid)) != len(eval_symmetries_grid):
            raise LfoInputError(f"model.eval_symmetries_grid must be a non-empty list of distinct integers in 1..{N_SYMMETRIES}, "
                             f"got {eval_symmetries_grid!r}")
        if net.get("norm") == "running":
            # adaptation normalises every demo and target by its own snippets (_batch_statistics), so
            # running statistics would never be used, only overwritten by the evaluation videos
            raise LfoInputError("model.net.norm=running: MetaLocalizer normalises with each batch's statistics in "
                                "every mode; use batch (the original), group or instance")
        most_views = max(eval_symmetries_grid) if eval_symmetries == AUTO else eval_symmetries
        if most_views > 1 and net.get("name") not in IMAGE_NETS:
            raise LfoInputError(
                f"model.eval_symmetries={eval_symmetries} turns image snippets (up to {most_views} views); model.net.name="
                f"{net.get('name')!r} is not an image network ({IMAGE_NETS}): set model.eval_symmetries=1"
            )
        if none_threshold is not None and none_threshold != AUTO and not (
            isinstance(none_threshold, (int, float)) and 0.0 < none_threshold < 1.0
        ):
            raise LfoInputError(f"model.none_threshold must lie in (0, 1), be null (off) or 'auto', got {none_threshold!r}")
        temporal.check_smoothing_settings(switch_penalty, median_window, auto=AUTO)
        # distinct in two decimals: the sweep's metric keys name a threshold by round(100 t)
        if (
            not none_threshold_grid
            or not all(0.0 < t < 1.0 for t in none_threshold_grid)
            or len({round(100 * t) for t in none_threshold_grid}) != len(none_threshold_grid)
        ):
            raise LfoInputError(
                f"model.none_threshold_grid must be a non-empty list of numbers in (0, 1) that differ in their first "
                f"two decimals, got {none_threshold_grid}"
            )
        if not switch_penalty_grid or min(switch_penalty_grid) < 0:
            raise LfoInputError(f"model.switch_penalty_grid must be a non-empty list of numbers >= 0, got {switch_penalty_grid}")
        self.save_hyperparameters()
        self.net: nn.Module | None = None
        if net.get("n_way") is not None:
            self._build_net(net)
        self._test_aggregators: dict[str, ProtocolAggregator] = {}
        self._none_counts: dict[str, np.ndarray] = {}
        # per test set: (query probabilities, query labels) of every pair, for the threshold sweep
        self.test_predictions: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        # what "auto" chose on validation (None: not chosen yet), with the scores behind the choice
        self.chosen_none_threshold: float | None = None
        self.chosen_switch_penalty: float | None = None
        self.penalty_scores: list[dict] = []  # validation smoothed mIoU per switch penalty
        self.chosen_decoding: str | None = None
        self.chosen_eval_symmetries: int | None = None
        self._warned_unchosen_views = False
        self.eval_symmetries_scores: list[dict] = []
        self.decoding_scores: list[dict] = []  # validation smoothed mIoU per decoding
        # "none" sweeps over none_threshold_grid: "validation" (what auto chose from), test sets
        self.none_sweeps: dict[str, list[dict]] = {}
        # during an evaluation with a head-only MAML: (set, video, view) -> backbone features
        self._feature_cache = VideoFeatureCache()

    @property
    def n_way(self) -> int:
        return int(self.hparams.net["n_way"])

    @property
    def max_demo_steps(self) -> int:
        """The most steps a demo may have (the localizer interface): the head's ``n_way`` classes."""
        return self.n_way

    @property
    def none_threshold(self) -> float | None:
        """The "none of the above" threshold in use (None: off, or "auto" not chosen yet)."""
        if self.hparams.none_threshold == AUTO:
            return self.chosen_none_threshold
        return self.hparams.none_threshold

    @property
    def switch_penalty(self) -> float:
        """The Viterbi switch penalty in use."""
        if self.hparams.switch_penalty == AUTO:
            return PROVISIONAL_SWITCH_PENALTY if self.chosen_switch_penalty is None else self.chosen_switch_penalty
        return float(self.hparams.switch_penalty)

    @property
    def decoding(self) -> str:
        """The temporal decoding of the smoothed metrics in use."""
        if self.hparams.decoding != AUTO:
            return self.hparams.decoding
        if self.chosen_decoding is not None:
            return self.chosen_decoding
        grid = self.hparams.decoding_grid
        return PROVISIONAL_DECODING if PROVISIONAL_DECODING in grid else grid[0]

    # ------------------------------------------------------------------------------------------
    # episodes

    def _episodes(self, batch: dict):
        """Yield (support_x, support_y, query_x, query_y) of each episode, padding removed."""
        n_way = int(batch["n_way"])
        if n_way != self.n_way:
            raise LfoInputError(f"the batch has n_way={n_way} but model.net.n_way={self.n_way}: set them equal")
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

    def adapt(self, support_x: torch.Tensor, support_y: torch.Tensor, video: tuple | None = None) -> nn.Module:
        """A copy of the network adapted to one demo (evaluation: no outer gradient kept); with
        `eval_symmetries` > 1, a :class:`SymmetryEnsemble` of one adapted copy per symmetry.
        `video`: the demo's key in an evaluation's feature cache (:meth:`_features`), if any."""
        views = self.eval_symmetries
        if self.hparams.eval_symmetries == AUTO and self.chosen_eval_symmetries is None and self._trainer is None \
                and not self._warned_unchosen_views:
            # lfo.localize, localized clips: no test run has chosen, and a checkpoint does not store the choice
            log.warning("model.eval_symmetries=auto is chosen on validation when the module is tested and is not "
                        "stored in its checkpoint: these adaptations use one view (load it with eval_symmetries=<n>, "
                        "e.g. runs.load_module(ckpt, eval_symmetries=8), for more)")
            self._warned_unchosen_views = True
        if views == 1:
            return self._adapt_one(support_x, support_y, video)
        if support_x.ndim != 5 or support_x.shape[-1] != support_x.shape[-2]:
            raise LfoInputError(
                f"model.eval_symmetries={views} turns square image snippets (N, C, T, H, W with H == W); these "
                f"inputs have shape {tuple(support_x.shape)}: set model.eval_symmetries=1"
            )
        return SymmetryEnsemble([self._adapt_one(support_x, support_y, video, k) for k in range(views)])

    def _adapt_one(self, support_x: torch.Tensor, support_y: torch.Tensor, video: tuple | None = None,
                   view: int = 0) -> nn.Module:
        """A copy adapted on the demo turned by symmetry ``view``."""
        steps = self.hparams.eval_inner_steps or self.hparams.inner_steps
        with torch.inference_mode(False), _batch_statistics(self.net):
            if self._adapts_head_only:
                head, _ = maml_adapt(self._maml(), self._features(support_x, video, view), support_y, None, steps,
                                     first_order=True)
                # the nets' contract: forward(x) == head(features(x)), features == backbone
                return nn.Sequential(self.net.backbone, head)
            # the whole network adapts, on the turned pixels themselves
            turned = _autograd_ready(dihedral(support_x, view)) if view else support_x
            if self.hparams.algorithm == "maml":
                adapted, _ = maml_adapt(self._maml(), turned, support_y, None, steps, first_order=True)
            else:
                adapted, _ = reptile_adapt(
                    self.net,
                    [(turned, support_y, None)],
                    steps,
                    self.hparams.inner_lr,
                    self.hparams.reptile_inner_optimizer,
                )
        return adapted

    @torch.no_grad()
    def class_probabilities(self, adapted: nn.Module, query_x: torch.Tensor, video: tuple | None = None) -> torch.Tensor:
        """(N, K) softmax of the adapted network on one target video; `video`: its key in an
        evaluation's feature cache (:meth:`_features`), if any."""
        if video is None or not self._feature_cache.active:
            with _batch_statistics(adapted):
                return adapted(query_x).softmax(dim=-1)
        # head-only adaptation: each view's adapted copy is (backbone, its own head)
        ensemble = isinstance(adapted, SymmetryEnsemble)
        views = list(adapted.views) if ensemble else [adapted]
        logits = [view[1](self._features(query_x, video, k)) for k, view in enumerate(views)]
        return (SymmetryEnsemble.combine(logits) if ensemble else logits[0]).softmax(dim=-1)

    @property
    def _adapts_head_only(self) -> bool:
        return self.hparams.algorithm == "maml" and self.hparams.inner_params == "head"

    def _start_feature_cache(self) -> None:
        """An evaluation starts: with head-only MAML, each video's features are computed once per view."""
        if self._adapts_head_only:
            self._feature_cache.start()

    def _features(self, x: torch.Tensor, video: tuple | None, view: int = 0) -> torch.Tensor:
        """``net.features`` of the snippets turned by symmetry ``view``, with the batch's statistics and
        no graph. During an evaluation (the weights fixed), ``video`` (set, index) names the snippets,
        and each (video, view) is computed, and turned, once."""
        def compute() -> torch.Tensor:
            with torch.inference_mode(False), torch.no_grad(), _batch_statistics(self.net):
                return self.net.features(dihedral(x, view) if view else x)

        return self._feature_cache.get(None if video is None else (*video, view), compute)

    def localize(self, support_x, support_y, query_x, n_way: int | None = None,
                 videos: tuple[tuple | None, tuple | None] = (None, None)) -> torch.Tensor:
        """One-shot localization of one unpadded episode: adapt on the demo, return the target's
        (Nq, K) class probabilities, exactly as validation and test compute them. ``videos``: the
        demo's and the target's keys in an evaluation's feature cache (``episode_video_keys``), if any.

        A class the demo never shows is no answer (`lfo.decoding.hold_out_class` episodes): its
        probability is zeroed, not renormalised, so mass on it pushes a snippet towards "none".
        """
        if n_way is not None and int(n_way) != self.n_way:
            raise LfoInputError(f"the episode has n_way={int(n_way)} but model.net.n_way={self.n_way}: set them equal")
        support_x, support_y, query_x = (_autograd_ready(t) for t in (support_x, support_y, query_x))
        probs = self.class_probabilities(self.adapt(support_x, support_y, videos[0]), query_x, videos[1])
        shown = torch.zeros(self.n_way, dtype=torch.bool, device=probs.device)
        shown[support_y[support_y >= 0]] = True
        return probs * shown

    def label(self, probs: torch.Tensor, smoothed: bool = False, method: str | None = None) -> torch.Tensor:
        """Target labels from probabilities: argmax (or the decoding; `method` names another of
        `lfo.decoding.DECODING_METHODS`), -1 below `none_threshold`."""
        method = method or (self.decoding if smoothed else "argmax")
        return temporal.decode(
            probs,
            method,
            switch_penalty=self.switch_penalty,
            median_window=self.hparams.median_window,
            none_threshold=self.none_threshold,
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

    @property
    def eval_symmetries(self) -> int:
        """The views each adaptation averages over, in use (model.eval_symmetries)."""
        if self.hparams.eval_symmetries != AUTO:
            return int(self.hparams.eval_symmetries)
        return 1 if self.chosen_eval_symmetries is None else self.chosen_eval_symmetries

    # ------------------------------------------------------------------------------------------
    # evaluation

    def _evaluate_episode(self, support_x, support_y, query_x, query_y, videos):
        probs = self.localize(support_x, support_y, query_x, videos=videos)
        # cross-entropy from the probabilities: log-probabilities are valid logits
        query_loss = masked_cross_entropy(probs.clamp_min(1e-12).log(), query_y)
        target = query_y.cpu().numpy()
        confidence = probs.max(dim=-1).values.cpu().numpy()
        pred = self.label(probs).cpu().numpy()
        record = raw_and_smoothed_metrics(pred, self.label(probs, smoothed=True).cpu().numpy(), target, confidence)
        return probs, pred, query_loss, record

    def on_validation_epoch_start(self) -> None:
        self._start_feature_cache()

    def on_validation_epoch_end(self) -> None:
        self._feature_cache.stop()

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        mious, accs, smoothed_mious, losses = [], [], [], []
        for episode, videos in zip(self._episodes(batch), episode_video_keys(batch, ("val", dataloader_idx))):
            _, _, query_loss, record = self._evaluate_episode(*episode, videos)
            mious.append(record["miou"])
            accs.append(record["acc"])
            smoothed_mious.append(record["miou_smoothed"])
            losses.append(query_loss.item())
        # epoch means over the pairs (batch-size weighted), averaged over processes under DDP;
        # one prefix per validation set (val, val_unseen), so no dataloader suffix
        prefix = loader_name(self.trainer, dataloader_idx, "val_set_names", "val")
        options = dict(batch_size=len(mious), sync_dist=True, add_dataloader_idx=False)
        self.log(f"{prefix}/miou", float(np.mean(mious)), prog_bar=True, **options)
        self.log(f"{prefix}/acc", float(np.mean(accs)), **options)
        self.log(f"{prefix}/miou_smoothed", float(np.mean(smoothed_mious)), **options)
        self.log(f"{prefix}/query_loss", float(np.mean(losses)), **options)

    # ------------------------------------------------------------------------------------------
    # choices made on validation episodes, before testing

    def _validation_pairs(self, loader, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(query probabilities, query labels) of the episodes of a validation loader, at most
        `trainer.limit_val_batches` batches (the same episodes on every process); ``name`` keeps
        its videos apart from other sets' in the feature cache."""
        limit = self.trainer.limit_val_batches
        if limit == 0:
            raise LfoInputError("trainer.limit_val_batches=0 leaves no validation episodes, on which the model's 'auto' "
                                "settings are chosen before testing: allow some, or name each setting's value")
        pairs = []
        for index, one_loader in enumerate(loader if isinstance(loader, (list, tuple)) else [loader]):
            n_batches = len(one_loader)
            n_batches = min(n_batches, limit) if isinstance(limit, int) else int(n_batches * limit)
            for batch_idx, batch in enumerate(one_loader):
                if batch_idx >= n_batches:
                    break
                batch = move_data_to_device(batch, self.device)
                for (support_x, support_y, query_x, query_y), videos in zip(
                        self._episodes(batch), episode_video_keys(batch, (name, index))):
                    probs = self.localize(support_x, support_y, query_x, videos=videos)
                    pairs.append((probs.cpu().numpy(), query_y.cpu().numpy()))
        return pairs

    @staticmethod
    def _choice_loader(datamodule):
        """The validation episodes the "auto" settings are chosen on: ``val_dataloader()``, or its
        first loader where it gives several (the others, such as ``val_unseen``, are for reading)."""
        loader = datamodule.val_dataloader() if datamodule is not None else None
        return loader[0] if isinstance(loader, (list, tuple)) and loader else loader

    def _choose_eval_symmetries(self, datamodule) -> list[tuple[np.ndarray, np.ndarray]]:
        """eval_symmetries=auto: the view count of best mean snippet mIoU on the validation
        episodes (ties: fewer views); returns those episodes' (probs, labels) at the choice."""
        loader = self._choice_loader(datamodule)
        pairs_of, self.eval_symmetries_scores = {}, []
        for views in sorted(self.hparams.eval_symmetries_grid):
            self.chosen_eval_symmetries = views
            pairs_of[views] = self._validation_pairs(loader, "val") if loader is not None else []
            if not pairs_of[views]:
                raise LfoInputError("model.eval_symmetries=auto chooses on validation episodes (datamodule.val_dataloader()); "
                                 "this datamodule gives none: name a number for model.eval_symmetries")
            miou = float(np.mean([snippet_miou(probs.argmax(-1), labels) for probs, labels in pairs_of[views]]))
            self.eval_symmetries_scores.append({"eval_symmetries": views, "miou": miou})
        best = max(self.eval_symmetries_scores, key=lambda row: (row["miou"], -row["eval_symmetries"]))
        self.chosen_eval_symmetries = int(self.trainer.strategy.broadcast(best["eval_symmetries"]))
        log.info("eval_symmetries=auto: %d on validation (mIoU %s)", self.chosen_eval_symmetries,
                 ", ".join(f"{row['eval_symmetries']} views {row['miou']:.4f}" for row in self.eval_symmetries_scores))
        return pairs_of[self.chosen_eval_symmetries]

    def on_test_start(self) -> None:
        """Choose the "auto" views, none threshold, switch penalty and decoding on validation
        episodes. The feature cache lives from here to the test's end (the weights do not change)."""
        self._start_feature_cache()
        try:
            self._choose_auto_settings()
        except BaseException:  # on_test_end will not come: nothing may outlive the evaluation
            self._feature_cache.stop()
            raise

    def _choose_auto_settings(self) -> None:
        datamodule = self.trainer.datamodule
        validation_pairs = self._choose_eval_symmetries(datamodule) if self.hparams.eval_symmetries == AUTO else None
        if self.hparams.none_threshold == AUTO:
            loader = getattr(datamodule, "none_val_dataloader", lambda: None)()
            pairs = self._validation_pairs(loader, "none_val") if loader is not None else []
            if not pairs:
                raise LfoInputError(
                    "model.none_threshold=auto chooses the threshold on validation episodes whose target shows a "
                    "goal the demo does not (datamodule.none_val_dataloader()); this datamodule gives none: "
                    "set data.none_test=true (reacher) or a number for model.none_threshold"
                )
            rows = temporal.none_threshold_sweep(pairs, self.hparams.none_threshold_grid)
            self.none_sweeps["validation"] = rows
            self.chosen_none_threshold = float(self.trainer.strategy.broadcast(temporal.best_none_threshold(rows)))
        choose_decoding = self.hparams.decoding == AUTO
        may_use_viterbi = self.hparams.decoding == "viterbi" or (choose_decoding and "viterbi" in self.hparams.decoding_grid)
        choose_penalty = self.hparams.switch_penalty == AUTO and may_use_viterbi
        if not (choose_penalty or choose_decoding):
            return
        if validation_pairs is not None:
            pairs = validation_pairs
        else:
            loader = self._choice_loader(datamodule)
            pairs = self._validation_pairs(loader, "val") if loader is not None else []
        if not pairs and choose_decoding:
            raise LfoInputError("model.decoding=auto chooses the decoding on validation episodes (datamodule.val_dataloader()); "
                             f"this datamodule gives none: name one of {temporal.DECODING_METHODS} for model.decoding")
        if not pairs:
            log.warning("switch_penalty=auto: no validation episodes; the smoothed metrics use %s", self.switch_penalty)
            return
        if choose_penalty:
            penalty, self.penalty_scores = temporal.best_switch_penalty(pairs, self.hparams.switch_penalty_grid, self.none_threshold)
            self.chosen_switch_penalty = float(self.trainer.strategy.broadcast(penalty))
        if choose_decoding:
            method, self.decoding_scores = temporal.best_decoding(
                pairs, self.hparams.decoding_grid, self.switch_penalty, self.hparams.median_window, self.none_threshold
            )
            self.chosen_decoding = self.trainer.strategy.broadcast(method)
            log.info("decoding=auto: %s on validation (smoothed mIoU %s)", self.chosen_decoding,
                     ", ".join(f"{row['decoding']} {row['miou_smoothed']:.4f}" for row in self.decoding_scores))

    def on_test_epoch_start(self) -> None:
        self._test_aggregators, self._none_counts, self.test_predictions = {}, {}, {}
        self.none_sweeps = {k: v for k, v in self.none_sweeps.items() if k == "validation"}

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        name = loader_name(self.trainer, dataloader_idx, "test_set_names")
        aggregator = self._test_aggregators.setdefault(name, ProtocolAggregator())
        none_counts = self._none_counts.setdefault(name, np.zeros(3, dtype=np.int64))
        repeats = batch["repeat"].tolist()
        episodes = zip(repeats, self._episodes(batch), episode_video_keys(batch, ("test", dataloader_idx)))
        for repeat, (support_x, support_y, query_x, query_y), videos in episodes:
            probs, pred, _, record = self._evaluate_episode(support_x, support_y, query_x, query_y, videos)
            aggregator.add(repeat, record)
            target = query_y.cpu().numpy()
            none_counts += temporal.none_counts(pred, target)
            self.test_predictions.setdefault(name, []).append((probs.cpu().numpy(), target))

    def on_test_epoch_end(self) -> None:
        for name, aggregator in self._test_aggregators.items():
            rows = np.concatenate(from_every_process(self.trainer, aggregator.as_rows()))
            aggregator = ProtocolAggregator.from_rows(rows, aggregator.names())
            for metric, (mean, std) in aggregator.compute().items():
                key = f"test/{metric}_{name}" if name else f"test/{metric}"
                self.log(key, mean, sync_dist=False)
                self.log(f"{key}_std", std, sync_dist=False)
            suffix = f"_{name}" if name else ""
            if self.none_threshold is not None:
                precision, recall = temporal.precision_recall(*np.sum(from_every_process(self.trainer, self._none_counts[name]), axis=0))
                self.log(f"test/none_precision{suffix}", precision, sync_dist=False)
                self.log(f"test/none_recall{suffix}", recall, sync_dist=False)
                self.log(f"test/none_f1{suffix}", temporal.none_f1(precision, recall), sync_dist=False)
            self._log_none_sweep(name, suffix)
        if self.none_threshold is not None:
            self.log("test/none_threshold", float(self.none_threshold), sync_dist=False)
        if self.decoding == "viterbi":
            self.log("test/viterbi_penalty", float(self.switch_penalty), sync_dist=False)
        # what decoding=auto chose from (each candidate's validation score) and what it chose (1.0;
        # averaged over seeds, the share of seeds that chose it)
        for row in self.decoding_scores:
            self.log(f"test/val_miou_smoothed_{row['decoding']}", row["miou_smoothed"], sync_dist=False)
        if self.chosen_decoding is not None:
            self.log(f"test/decoding_chosen_{self.chosen_decoding}", 1.0, sync_dist=False)
        for row in self.eval_symmetries_scores:
            self.log(f"test/val_miou_symmetries_{row['eval_symmetries']}", row["miou"], sync_dist=False)
        self.log("test/eval_symmetries", float(self.eval_symmetries), sync_dist=False)

    def on_test_end(self) -> None:
        self._feature_cache.stop()

    def _log_none_sweep(self, name: str, suffix: str) -> None:
        """Sets whose ground truth has -1: precision/recall/F1 of "none" at every grid threshold
        (`test/none_precision@50_<set>` for 0.5), pooled over the pairs of every process."""
        grid = self.hparams.none_threshold_grid
        pairs = self.test_predictions.get(name, [])
        totals = temporal.none_sweep_totals(pairs, grid) if pairs else np.zeros((len(grid), len(temporal.SWEEP_TOTALS)))
        gathered = from_every_process(self.trainer, (totals, len(pairs)))
        totals, n_pairs = sum(t for t, _ in gathered), sum(n for _, n in gathered)
        tp, fn = totals[0, 0], totals[0, 2]
        if n_pairs == 0 or tp + fn == 0:
            return  # no snippet to find: "none" recall is undefined at every threshold
        rows = temporal.sweep_rows(grid, totals, n_pairs)
        self.none_sweeps[name] = rows
        for row in rows:
            at = f"@{round(100 * row['threshold'])}"
            for metric in ("none_precision", "none_recall", "none_f1"):
                self.log(f"test/{metric}{at}{suffix}", row[metric], sync_dist=False)

    def none_threshold_sweep(self, set_name: str, thresholds) -> list[dict]:
        """Precision/recall of "none" and mIoU on the last test run's pairs of `set_name`, per threshold."""
        if set_name not in self.test_predictions:
            raise KeyError(f"no test predictions for set {set_name!r}; have {sorted(self.test_predictions)}")
        return temporal.none_threshold_sweep(self.test_predictions[set_name], thresholds)
