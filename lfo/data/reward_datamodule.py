"""LightningDataModule of reward learning (``data=reward_clips``): frame pairs from one task's clips.

Videos: every video of one task (``data.task``: its colour ids; null = the split's first task) in
split ``data.split`` of the video store generated from ``data.dataset`` (a
``lfo.data.reacher_videos`` preset dict such as ``{preset: A, seed: 1}``: new videos of preset A's
tasks, none of which the localizer was trained on), or a list handed over directly (``videos=``,
for tests and notebooks). Video ``data.demo_index`` of them is the one-shot
demo: its goal order defines the subtasks (subtask k = reaching its k-th goal colour).

Split: 80/20 by video (``data.val_fraction``), the demo always in training. Clips come from the
training videos according to ``data.clip_source`` (:mod:`lfo.data.clips`); clips shorter than
``data.min_clip_length`` frames are dropped, and every subtask must keep ``data.min_clips``.

Loaders:
- train: ``train_pairs_per_epoch`` fresh random pairs per epoch, batches of ``batch_size``;
- val: (0) ``val_pairs`` fixed pairs from the held-out videos' clips of the same source (none for
  ``single_demo``, which has only the demo), (1) the held-out videos' ground-truth segments, one
  at a time, for the reward-quality metrics (Spearman); test: the same as val.

With ``clip_source=localizer``, ``data.localizer_decoding`` says how the snippet probabilities
become labels (:data:`LOCALIZER_DECODINGS`) and, beyond the paper, ``data.localizer_keep_fraction``
keeps the clips of only the videos the localizer is most confident about, and
``data.localizer_boundary_trim`` cuts frames off the clip ends the localizer placed at a boundary,
after ``data.localizer_boundary_snap`` has moved those boundaries to where the arm sets off again.
Beyond the paper, ``data.off_demo_frames=N`` renders N frames of the task's scene at random poses
(:func:`render_off_demo_frames`) and makes ``data.off_demo_fraction`` of the training pairs "an
off-demo frame before a clip's end" (:class:`lfo.data.clips.FramePairDataset`);
``data.near_pair_fraction`` of them are at most ``data.near_pair_gap`` frames apart.

``task_info`` (read by the reward module and kept in its checkpoints): ``task_colors``,
``subtask_colors``, ``n_joints``, ``clip_source`` and the demo's ``demo_states``,
``demo_actions``, ``demo_labels`` (behavioural cloning) and ``demo_goal_frames`` (its last frame of
each subtask, for the potential form of the reward).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from lfo import decoding as temporal
from lfo.data import clips as C
from lfo.data.episodes import (SNIPPET_LENGTH, SNIPPET_STRIDE, EpochSampler, SnippetVideo, batches_done_this_epoch,
                               to_unit_float)
from lfo.errors import LfoInputError

log = logging.getLogger(__name__)


def _plain(value):
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    if hasattr(value, "items"):
        return {str(k): _plain(v) for k, v in value.items()}
    return [_plain(v) for v in value]


def load_localizer(ckpt_path: str | Path, n_subtasks: int, device: torch.device):
    """The localizer of ``ckpt_path`` on ``device``: a MetaLocalizer, or a ClassifierLocalizer
    (nearest demo snippet, any number of steps). Clear errors for a missing file, a checkpoint of
    another kind, or a meta-trained one for another number of steps than the task has."""
    from lfo.localize import load_localizer as load_video_localizer

    localizer, _, _ = load_video_localizer(ckpt_path, device, setting="data.localizer_ckpt")
    steps = localizer.max_demo_steps
    if steps is not None and steps != n_subtasks:
        raise LfoInputError(
            f"data.localizer_ckpt={ckpt_path}: a localizer for {steps}-step tasks, but the task has "
            f"{n_subtasks} subtasks (data.n_subtasks); train one with model.net.n_way={n_subtasks}"
        )
    return localizer


# data.localizer_decoding: "argmax" (per snippet, the paper), "model" (the checkpoint's own
# temporal decoding) or a method of lfo.decoding; "segments" labels each subtask one contiguous run
LOCALIZER_DECODINGS = ("argmax", "model", "viterbi", "median", "segments")


@dataclass
class Localization:
    """One target video's snippet labels (subtask ids, -1 = none of the above) and the localizer's
    confidence in them: the mean log-probability of the decoded labels (the best class for -1)."""

    labels: np.ndarray
    confidence: float


def localize_videos(ckpt_path: str | Path, demo, targets: Sequence, subtask_colors: Sequence[int],
                    decoding: str = "argmax") -> list[Localization]:
    """One-shot localization: adapt the checkpoint's localizer on the demo (labels = subtask index;
    a classifier keeps the demo's snippet features), then label every 16-frame snippet (stride 8)
    of each target video with ``decoding`` (:data:`LOCALIZER_DECODINGS`)."""
    from lfo.localize import label_target  # the command-line localizer's own labelling (loads cv2 and plots)

    if decoding not in LOCALIZER_DECODINGS:
        raise LfoInputError(f"data.localizer_decoding: expected one of {LOCALIZER_DECODINGS}, got {decoding!r}")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    localizer = load_localizer(ckpt_path, len(subtask_colors), device)
    if decoding == "model":
        decoding = temporal.stored_decoding(localizer, f"data.localizer_decoding=model ({ckpt_path})")
    local = np.full(len(demo.labels), -1, dtype=np.int64)
    for k, color in enumerate(subtask_colors):
        local[np.asarray(demo.labels) == color] = k
    support = SnippetVideo.from_frames(np.asarray(demo.frames), local, task_id=0)
    keep = support.labels >= 0
    missing = sorted(set(range(len(subtask_colors))) - set(support.labels[keep].tolist()))
    if missing:  # the localizer would adapt without that class and never predict it
        raise LfoInputError(
            f"data.demo_index: the demo's subtask(s) {missing} (colours {[subtask_colors[k] for k in missing]}) hold no "
            f"whole {SNIPPET_LENGTH}-frame snippet at stride {SNIPPET_STRIDE} (a step under {SNIPPET_LENGTH + SNIPPET_STRIDE - 1} "
            f"frames may hold none), so the localizer cannot adapt to them: choose another demo"
        )
    support_x = to_unit_float(support.items()[keep]).to(device)
    support_y = torch.as_tensor(support.labels[keep], device=device)
    adapted = localizer.adapt(support_x, support_y)
    predictions = []
    for video in targets:
        _, labels, probs = label_target(localizer, adapted, np.asarray(video.frames), len(subtask_colors),
                                        SNIPPET_LENGTH, decoding, device)
        chosen = np.where(labels >= 0, labels, probs.argmax(axis=1))
        confidence = np.log(np.maximum(np.take_along_axis(probs, chosen[:, None], axis=1), 1e-12)).mean()
        predictions.append(Localization(labels, float(confidence)))
    return predictions


def demo_goal_frames(demo, subtask_colors: Sequence[int]) -> np.ndarray:
    """``(K, H, W, 3)`` uint8: the demo's last frame of each subtask (its goal, as the demo shows it)."""
    labels = np.asarray(demo.labels)
    frames = []
    for k, color in enumerate(subtask_colors):
        where = np.flatnonzero(labels == color)
        if where.size == 0:
            raise LfoInputError(f"the demo has no frame of subtask {k} (colour {color})")
        frames.append(np.asarray(demo.frames[where[-1]]))
    return np.stack(frames)


def render_off_demo_frames(task_info: dict, n_frames: int, seed: int, image_size: int = 64) -> np.ndarray:
    """``(n_frames, H, W, 3)`` uint8 frames of the task's scene at random arm poses and target layouts
    (the env's reset distribution): states of the robot's own env that no demonstration needs to show."""
    from tqdm.auto import tqdm

    from lfo.rl.ppo import make_task_env

    env = make_task_env(task_info, goal_sequence=(0,), image_size=image_size)
    try:
        env.reset(seed=seed)
        frames = []
        for _ in tqdm(range(n_frames), desc="off-demo frames", leave=False):
            env.reset()
            frames.append(env.render())
    finally:
        env.close()
    return np.stack(frames)


class RewardClipDataModule(L.LightningDataModule):
    def __init__(
        self,
        dataset: dict | None = None,
        data_dir: str = "data",
        split: str = "train",
        task: Sequence[int] | None = None,
        videos: Sequence | None = None,
        n_subtasks: int = 2,
        demo_index: int = 0,
        max_videos: int | None = None,
        clip_source: str = "gt",
        localizer_ckpt: str | None = None,
        localizer_decoding: str | bool = "argmax",
        localizer_keep_fraction: float = 1.0,
        localizer_boundary_trim: int = 0,
        localizer_boundary_snap: int = 0,
        min_clip_length: int = C.DEFAULT_MIN_CLIP_LENGTH,
        min_clips: int = 1,
        val_fraction: float = 0.2,
        train_pairs_per_epoch: int = 3200,
        val_pairs: int = 640,
        batch_size: int = 32,
        num_workers: int = 0,
        seed: int = 0,
        augment: bool = False,
        off_demo_frames: int = 0,
        off_demo_fraction: float = 0.25,
        near_pair_fraction: float = 0.0,
        near_pair_gap: int = 8,
    ):
        super().__init__()
        if clip_source not in C.CLIP_SOURCES:
            raise LfoInputError(f"data.clip_source: expected one of {C.CLIP_SOURCES}, got {clip_source!r}")
        if clip_source == "localizer" and not localizer_ckpt:
            raise LfoInputError("data.clip_source=localizer needs data.localizer_ckpt=<a MetaLocalizer or classifier checkpoint>")
        if isinstance(localizer_decoding, bool):  # the earlier switch: false = argmax, true = the model's decoding
            localizer_decoding = "model" if localizer_decoding else "argmax"
        if localizer_decoding not in LOCALIZER_DECODINGS:
            raise LfoInputError(f"data.localizer_decoding: expected one of {LOCALIZER_DECODINGS}, got {localizer_decoding!r}")
        if not 0.0 < localizer_keep_fraction <= 1.0:
            raise LfoInputError(f"data.localizer_keep_fraction: expected a number in (0, 1], got {localizer_keep_fraction!r}")
        for key, value, minimum in [("n_subtasks", n_subtasks, 1), ("min_clip_length", min_clip_length, 2),
                                    ("min_clips", min_clips, 1), ("batch_size", batch_size, 1),
                                    ("train_pairs_per_epoch", train_pairs_per_epoch, 1), ("val_pairs", val_pairs, 0),
                                    ("off_demo_frames", off_demo_frames, 0),
                                    ("localizer_boundary_trim", localizer_boundary_trim, 0),
                                    ("localizer_boundary_snap", localizer_boundary_snap, 0)]:
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise LfoInputError(f"data.{key}: expected an integer >= {minimum}, got {value!r}")
        # plain containers (not Hydra's DictConfig/ListConfig): checkpoints load with weights_only
        dataset = _plain(dataset)
        task = _plain(task)
        self.save_hyperparameters(ignore=["videos"])
        self._given_videos = list(videos) if videos is not None else None
        self.videos: list = []
        self.task_info: dict = {}
        self.train_clips: list[list[C.Clip]] = []
        self.val_clips: list[list[C.Clip]] = []
        self.quality_segments: list[C.Clip] = []
        self.train_videos: list[int] = []
        self.val_videos: list[int] = []
        self.off_demo: np.ndarray | None = None

    # ---- videos ---------------------------------------------------------------------------------
    def _store_videos(self) -> list:
        from lfo.data import reacher_videos

        hp = self.hparams
        dataset = dict(hp.dataset) if hp.dataset else {"preset": "A"}
        path = reacher_videos.ensure_dataset(dataset, hp.data_dir)
        store = reacher_videos.VideoStore(path)
        if hp.split not in store.splits:
            raise LfoInputError(f"{path}: data.split={hp.split!r} not in the store (it has {sorted(store.splits)})")
        tasks = {int(t): tuple(sorted(int(c) for c in colors)) for t, colors in store.tasks(hp.split).items()}
        wanted = tuple(sorted(int(c) for c in hp.task)) if hp.task is not None else None
        matches = [t for t, colors in sorted(tasks.items()) if wanted is None or colors == wanted]
        if not matches:
            raise LfoInputError(
                f"{path}: data.task={list(wanted)} is not a task of split {hp.split!r} (its tasks: {sorted(tasks.values())})"
            )
        task_id = matches[0]
        return [v for v in store.load(hp.split) if int(v.task_id) == task_id]

    def prepare_data(self) -> None:
        if self._given_videos is None:
            self._store_videos()  # generates the dataset once if needed

    def setup(self, stage: str | None = None) -> None:
        if self.task_info:
            return
        hp = self.hparams
        videos = self._given_videos if self._given_videos is not None else self._store_videos()
        if hp.max_videos is not None:
            videos = videos[: hp.max_videos]
        if not 0 <= hp.demo_index < len(videos):
            raise LfoInputError(f"data.demo_index={hp.demo_index} but the task has {len(videos)} videos")
        self.videos = videos
        demo = videos[hp.demo_index]
        subtask_colors = [int(c) for c in demo.goal_sequence]
        if len(subtask_colors) != hp.n_subtasks:
            raise LfoInputError(
                f"data.n_subtasks={hp.n_subtasks} but the demo (video {hp.demo_index}) has "
                f"{len(subtask_colors)} subtasks (goal colours {subtask_colors})"
            )
        self.task_info = {
            "task_colors": [int(c) for c in demo.colors],
            "subtask_colors": subtask_colors,
            "n_joints": int(np.asarray(demo.actions).shape[1]),
            "clip_source": hp.clip_source,
            "demo_states": torch.as_tensor(np.asarray(demo.states, dtype=np.float32)),
            "demo_actions": torch.as_tensor(np.asarray(demo.actions, dtype=np.float32)),
            "demo_labels": torch.as_tensor(np.asarray(demo.labels, dtype=np.int64)),
            "demo_goal_frames": torch.as_tensor(demo_goal_frames(demo, subtask_colors)),
        }

        rng = np.random.default_rng((hp.seed, 5))
        self.train_videos, self.val_videos = C.split_videos(
            range(len(videos)), hp.val_fraction, rng, keep_in_train=[hp.demo_index]
        )
        train_clips = self._clips(self.train_videos)
        self.train_clips = C.clips_by_subtask(C.drop_short(train_clips, hp.min_clip_length), hp.n_subtasks)
        C.check_enough_clips(self.train_clips, hp.min_clips,
                             f"data.clip_source={hp.clip_source} on {len(self.train_videos)} training videos")
        val_clips = [] if hp.clip_source == "single_demo" else self._clips(self.val_videos)
        self.val_clips = C.clips_by_subtask(C.drop_short(val_clips, hp.min_clip_length), hp.n_subtasks)
        self.quality_segments = C.drop_short(C.gt_clips(videos, self.val_videos, subtask_colors), hp.min_clip_length)
        if hp.off_demo_frames:
            self.off_demo = render_off_demo_frames(self.task_info, hp.off_demo_frames, seed=hp.seed,
                                                   image_size=int(np.asarray(demo.frames).shape[1]))
        log.info("reward clips (%s): train %s, val %s per subtask; %d held-out segments",
                 hp.clip_source, [len(c) for c in self.train_clips], [len(c) for c in self.val_clips],
                 len(self.quality_segments))

    def _clips(self, video_indices: list[int]) -> list[C.Clip]:
        hp = self.hparams
        colors = self.task_info["subtask_colors"]
        if hp.clip_source == "gt":
            return C.gt_clips(self.videos, video_indices, colors)
        if hp.clip_source == "single_demo":
            return C.gt_clips(self.videos, [hp.demo_index], colors)
        if hp.clip_source == "unsegmented":
            return C.unsegmented_clips(self.videos, video_indices, hp.n_subtasks)
        # localizer: the demo's own segments plus what the localizer finds in the other videos
        targets = [v for v in video_indices if v != hp.demo_index]
        clips = C.gt_clips(self.videos, [hp.demo_index], colors) if hp.demo_index in video_indices else []
        return clips + self._localized_clips(targets)

    def _localized_clips(self, targets: list[int]) -> list[C.Clip]:
        """Clips of the videos the localizer labels most confidently (``localizer_keep_fraction``)."""
        hp = self.hparams
        predictions = localize_videos(
            hp.localizer_ckpt, self.videos[hp.demo_index], [self.videos[v] for v in targets],
            self.task_info["subtask_colors"], decoding=hp.localizer_decoding,
        )
        kept = C.most_confident([p.confidence for p in predictions], hp.localizer_keep_fraction)
        if len(kept) < len(targets):
            log.info("localized clips: kept the %d of %d videos the localizer is most confident about", len(kept), len(targets))
        clips = []
        for i in kept:
            frames = self.videos[targets[i]].frames
            clips += C.localized_clips(targets[i], predictions[i].labels, len(frames), hp.n_subtasks,
                                       hp.localizer_boundary_trim, hp.localizer_boundary_snap, frames)
        return clips

    # ---- loaders --------------------------------------------------------------------------------
    @property
    def _frames(self) -> list[np.ndarray]:
        return [v.frames for v in self.videos]

    def train_dataloader(self) -> DataLoader:
        hp = self.hparams
        dataset = C.FramePairDataset(self._frames, self.train_clips, hp.train_pairs_per_epoch, seed=hp.seed, augment=hp.augment,
                                     off_demo_frames=self.off_demo,
                                     off_demo_fraction=hp.off_demo_fraction if self.off_demo is not None else 0.0,
                                     near_pair_fraction=hp.near_pair_fraction, near_pair_gap=hp.near_pair_gap)
        # pair i is drawn from (seed, i) and epoch e takes i = e * n .. (e + 1) * n - 1: fresh pairs every
        # epoch, shared out among DDP processes, and a run resumed mid-epoch goes on where it stopped
        sampler = EpochSampler(hp.train_pairs_per_epoch).skip_batches(batches_done_this_epoch(self.trainer),
                                                                      hp.batch_size, drop_last=False)
        return DataLoader(dataset, batch_size=hp.batch_size, sampler=sampler, num_workers=hp.num_workers,
                          persistent_workers=hp.num_workers > 0)

    @property
    def has_val_pairs(self) -> bool:
        """Whether validation has pairs of the clip source (so val/pair_acc and val/loss are logged):
        not for ``single_demo``, whose only clips are the demo's, all in training."""
        return self.hparams.val_pairs > 0 and all(self.val_clips)

    def _eval_loaders(self) -> list[DataLoader]:
        hp = self.hparams
        loaders = []
        if self.has_val_pairs:
            pairs = C.FramePairDataset(self._frames, self.val_clips, hp.val_pairs, seed=hp.seed + 1)
            loaders.append(DataLoader(pairs, batch_size=hp.batch_size, num_workers=hp.num_workers))
        if self.quality_segments:
            loaders.append(DataLoader(C.SegmentDataset(self._frames, self.quality_segments), batch_size=None))
        return loaders

    def val_dataloader(self) -> list[DataLoader]:
        return self._eval_loaders()

    def test_dataloader(self) -> list[DataLoader]:
        return self._eval_loaders()
