"""``model=reward_pairwise``: one time-ordering network g per subtask, trained on frame pairs.

Loss (paper eq. 3): sigmoid cross-entropy of g(o_t, o_t') against 1(t < t'), per subtask, summed
(with ``model.ensemble`` > 1, per member of the subtask's ensemble, averaged over members).

Batches (``lfo.data.reward_datamodule``):
- train / first val loader: ``{"frames": (B, K, 2, H, W, 3) uint8, "label": (B, K)}``;
- second val (and test) loader: one held-out ground-truth segment at a time,
  ``{"frames": (T, H, W, 3) uint8, "subtask": int}``.

Metrics: ``train/loss``, ``train/pair_acc``, ``val/loss``, ``val/pair_acc`` and the reward-quality
metrics of the issue: ``val/spearman_own`` = mean Spearman between time and the cumulative reward of
subtask k's function along held-out segments of subtask k (should be high), ``val/spearman_other``
= the same along the other subtasks' segments (should be low or negative); per subtask
``val/spearman_own_subtask_<k>``, ``val/spearman_other_subtask_<k>``. Test: the same under ``test/``.

With ``figure`` the end of training writes ``<run>/plots/reward_cumulative.png`` (the paper's
Fig. 3): the cumulative reward of every subtask's function along the first held-out two-step
video, with the ground-truth subtask shaded (:func:`subtask_reward_curves` gives the numbers).

The task the reward was learned for (target colours, the demo's subtask order, the demo's
state-action pairs for behavioural cloning) is copied from the DataModule's ``task_info`` and kept
in checkpoints, so a reward checkpoint alone is enough to build the RL environments.
"""

from __future__ import annotations

import copy
from pathlib import Path

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lfo.data.clips import spearman
from lfo.errors import LfoInputError
from lfo.models.checkpoints import forget_init_from
from lfo.models.components.reward_net import LearnedReward, TimeOrderEnsemble, TimeOrderNet, frames_to_input
from lfo.runs import from_every_process, read_checkpoint

TASK_INFO_KEY = "lfo_reward_task"


class RewardPairwiseModule(L.LightningModule):
    def __init__(
        self,
        n_subtasks: int = 2,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        image_size: int = 64,
        embed_dim: int = 32,
        hidden_dim: int = 32,
        order_head: str = "concat",
        embedder: str = "paper",
        ensemble: int = 1,
        reward_form: str = "progress",
        reward_scale: float = 1.0,
        init_from: str | None = None,
        figure: bool = True,
    ):
        super().__init__()
        if n_subtasks < 1:
            raise LfoInputError(f"model.n_subtasks must be >= 1, got {n_subtasks}")
        self.save_hyperparameters()
        if reward_form not in LearnedReward.FORMS:
            raise LfoInputError(f"model.reward_form must be one of {LearnedReward.FORMS}, got {reward_form!r}")
        if reward_form == "potential" and order_head != "difference":
            raise LfoInputError("model.reward_form=potential needs model.order_head=difference (a per-frame score h)")
        if isinstance(ensemble, bool) or not isinstance(ensemble, int) or ensemble < 1:
            raise LfoInputError(f"model.ensemble must be an integer >= 1 (g's per subtask), got {ensemble!r}")

        def subtask_net() -> TimeOrderNet | TimeOrderEnsemble:
            members = [TimeOrderNet(image_size, embed_dim, hidden_dim, order_head, embedder) for _ in range(ensemble)]
            return members[0] if ensemble == 1 else TimeOrderEnsemble(members)

        self.nets = nn.ModuleList(subtask_net() for _ in range(n_subtasks))
        self.task_info: dict = {}
        self._quality: dict[str, list[list[float]]] = {}
        self._pair_stats: list[tuple[float, float, int]] = []  # (loss sum, accuracy sum, pairs) per batch
        if init_from:
            self._load_weights(init_from)

    # ---- the task and the rewards --------------------------------------------------------------
    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        info = getattr(datamodule, "task_info", None)
        if info:
            n_data = len(info["subtask_colors"])
            if n_data != self.hparams.n_subtasks:
                raise LfoInputError(
                    f"model.n_subtasks={self.hparams.n_subtasks} but the data's task has {n_data} subtasks "
                    f"(data.n_subtasks / the demo's goal sequence); set them equal"
                )
            self.task_info = dict(info)
        if stage == "fit" and datamodule is not None and not getattr(datamodule, "has_val_pairs", True):
            monitor = getattr(self.trainer.checkpoint_callback, "monitor", None)
            # logged only from validation pairs (_log_epoch)
            if monitor in ("val/loss", "val/pair_acc"):
                raise LfoInputError(
                    f"callbacks.model_checkpoint.monitor={monitor} is never logged: data.clip_source="
                    f"{datamodule.hparams.clip_source} leaves no held-out clips for validation pairs; set "
                    f"checkpoint_monitor=null (keep the final weights)"
                )

    def reward(self, subtask: int, scale: float | None = None) -> LearnedReward:
        """A frozen copy of subtask ``subtask``'s g as a :class:`LearnedReward` (on this module's
        device), in the form ``model.reward_form``."""
        if not 0 <= subtask < len(self.nets):
            raise ValueError(f"subtask {subtask} not in this reward model (it has {len(self.nets)} subtasks)")
        scale = self.hparams.reward_scale if scale is None else scale
        form = self.hparams.get("reward_form", "progress")
        goal_frame = None
        if form == "potential":
            goals = self.task_info.get("demo_goal_frames")
            if goals is None:
                raise LfoInputError("model.reward_form=potential needs the demo's goal frames in the checkpoint's task "
                                 "(reward checkpoints written since they were added)")
            goal_frame = goals[subtask]
        return LearnedReward(copy.deepcopy(self.nets[subtask]), scale=scale, form=form, goal_frame=goal_frame)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[TASK_INFO_KEY] = self.task_info
        forget_init_from(checkpoint)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.task_info = dict(checkpoint.get(TASK_INFO_KEY, {}))

    def _load_weights(self, path: str) -> None:
        """``model.init_from``: weights only (fresh optimizer), from a reward checkpoint of the same shape."""
        state = read_checkpoint(path, "model.init_from")
        state = state.get("state_dict", state)
        missing, unexpected = self.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise LfoInputError(
                f"model.init_from={path}: not a reward_pairwise checkpoint with {self.hparams.n_subtasks} "
                f"subtasks (missing {missing[:3]}, unexpected {unexpected[:3]})"
            )

    # ---- training ------------------------------------------------------------------------------
    def _pair_losses(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-subtask mean BCE ``(K,)`` and pair accuracy ``(K,)``."""
        frames = frames_to_input(batch["frames"], self.device)  # (B, K, 2, 3, H, W)
        labels = batch["label"].to(self.device)
        losses, accuracies = [], []
        for k, net in enumerate(self.nets):
            # an ensemble's members each learn from their own loss (the mean over members: each
            # member's gradient is its own loss's, Adam removes the 1/N)
            member_logits = [member(frames[:, k, 0], frames[:, k, 1]) for member in net.members]
            losses.append(torch.stack([F.binary_cross_entropy_with_logits(l, labels[:, k]) for l in member_logits]).mean())
            logits = torch.stack(member_logits).mean(0)
            accuracies.append(((logits > 0).float() == labels[:, k]).float().mean())
        return torch.stack(losses), torch.stack(accuracies)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        losses, accuracies = self._pair_losses(batch)
        batch_size = batch["label"].shape[0]
        self.log("train/loss", losses.mean(), prog_bar=True, batch_size=batch_size)
        self.log("train/pair_acc", accuracies.mean(), batch_size=batch_size)
        # the nets are independent: the sum gives each the gradient of its own loss
        return losses.sum()

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    # ---- validation / test ---------------------------------------------------------------------
    def _segment_quality(self, segment: dict) -> None:
        frames = segment["frames"]
        if frames.shape[0] < 2:
            return
        x = frames_to_input(frames, self.device)
        own = int(segment["subtask"])
        for k, net in enumerate(self.nets):
            embeddings = net.embed(x)
            g = net.order_logit(embeddings[:1].expand_as(embeddings), embeddings)
            key = "own" if k == own else "other"
            self._quality.setdefault(key, [[] for _ in self.nets])[k].append(spearman(g).item())

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        if "label" in batch:
            losses, accuracies = self._pair_losses(batch)
            n = int(batch["label"].shape[0])
            # sums over the batch's pairs: the epoch's means weigh a short last batch by its size
            self._pair_stats.append((float(losses.mean()) * n, float(accuracies.mean()) * n, n))
        else:
            self._segment_quality(batch)

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        self.validation_step(batch, batch_idx, dataloader_idx)

    def _log_epoch(self, prefix: str) -> None:
        # every process's pairs and segments (DDP), so that each rank logs (and monitors) the same numbers
        stats = [row for part in from_every_process(self.trainer, self._pair_stats) for row in part]
        quality: dict[str, list[list[float]]] = {}
        for part in from_every_process(self.trainer, self._quality):
            for key, per_subtask in part.items():
                merged = quality.setdefault(key, [[] for _ in per_subtask])
                for k, values in enumerate(per_subtask):
                    merged[k].extend(values)
        if stats:
            pairs = sum(n for _, _, n in stats)
            self.log(f"{prefix}/loss", sum(loss for loss, _, _ in stats) / pairs, sync_dist=False)
            self.log(f"{prefix}/pair_acc", sum(acc for _, acc, _ in stats) / pairs, prog_bar=True, sync_dist=False)
        for key, per_subtask in quality.items():
            means = [sum(v) / len(v) for v in per_subtask if v]
            if means:
                self.log(f"{prefix}/spearman_{key}", sum(means) / len(means), prog_bar=key == "own", sync_dist=False)
            for k, values in enumerate(per_subtask):
                if values:
                    self.log(f"{prefix}/spearman_{key}_subtask_{k}", sum(values) / len(values), sync_dist=False)
        self._pair_stats, self._quality = [], {}

    def on_fit_end(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if not self.hparams.figure or not getattr(datamodule, "val_videos", None) or not self.task_info:
            return
        if self.trainer.is_global_zero:
            video = datamodule.videos[datamodule.val_videos[0]]
            path = Path(self.trainer.default_root_dir) / "plots" / "reward_cumulative.png"
            write_reward_figure(self, video.frames, video.labels, path)
            from lfo import plots  # matplotlib only when a figure is drawn

            plots.log_images(self.trainer.loggers, "reward/cumulative", [path], step=self.trainer.global_step)

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")


def subtask_reward_curves(module: RewardPairwiseModule, frames) -> dict[int, torch.Tensor]:
    """Per-step learned reward ``(T-1,)`` of every subtask's function along one execution ``(T, H, W, 3)``."""
    frames = torch.as_tensor(frames)[None]
    return {k: module.reward(k)(frames)[0].cpu() for k in range(len(module.nets))}


def write_reward_figure(module: RewardPairwiseModule, frames, labels, path: str | Path) -> Path:
    """The paper's Fig. 3 for one execution: cumulative reward of each subtask's function; the
    subtask being executed (from the per-frame colour ``labels``) shaded behind."""
    from lfo import plots
    from lfo.envs.colors import color_rgb

    colors = list(module.task_info["subtask_colors"])
    labels = np.asarray(labels)
    subtask_of_step = np.array([colors.index(c) if c in colors else -1 for c in labels[1:]])
    curves = {f"subtask {k} (colour {colors[k]})": r for k, r in subtask_reward_curves(module, frames).items()}
    fig = plots.cumulative_reward_figure(
        curves, subtask_labels=subtask_of_step, subtask_names=[f"executing subtask {k}" for k in range(len(colors))],
        subtask_colors=[color_rgb(c) for c in colors], title="cumulative learned reward along a two-step execution",
    )
    return plots.save_figure(fig, path)
