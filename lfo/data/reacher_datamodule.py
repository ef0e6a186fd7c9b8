"""LightningDataModule of the reacher localization experiments (Table I, panels A-C).

- ``prepare_data``: generates the preset's videos once (``ensure_dataset``; reused afterwards).
- ``setup``: loads each needed split into memory once (uint8 frames; snippets are cut and turned
  into float [0, 1] when a batch is built) and splits every meta-train task's videos into train
  and held-out (80/20, at least 2 held out per task so that evaluation has pairs; tasks of few
  videos, as in preset C: "Held-out split" below).
- train: ``train_sampling: episodes`` -> meta-batches of ``meta_batch_size`` episodes (demo =
  support, target = query); ``snippets`` -> batches of ``snippet_batch_size`` single snippets
  with global colour labels re-indexed over the training colours (the classifier baseline).
- val: ``val_videos_per_task`` further videos of each meta-train task, taken from its training
  part (so that checkpoint selection by ``val/miou`` never sees a test video; tasks that would
  keep fewer than 2 training videos give none; ``0``, or no task qualifying: the held-out
  videos, as the original did), ``val_repeats`` repeats of at most ``val_max_pairs_per_task``
  pairs per task (a cheaper version of the protocol).
- ``unseen_val_colors`` (beyond the paper; off by default): a second validation set, ``val_unseen``,
  of tasks over colours that neither the training nor any test split uses, generated into a file
  of its own (``unseen_val_videos_per_task`` videos of each pair/triple of those colours, a seed
  of its own). The first validation set only holds videos of the training tasks, so it cannot
  tell how a setting does on colours it never trained on; this one can, without a test video.
  ``val_dataloader()`` is then ``[val, val_unseen]``; their metrics are ``val/*`` and
  ``val_unseen/*`` (``val_set_names``). Checkpoints and the models' "auto" settings are still
  chosen on ``val``: the new set is for reading.
- test, in this order (``test_set_names``): ``same_task`` (the held-out videos again, full
  protocol), ``unseen_task`` (split ``test_unseen``), then ``bad_policy_arm`` and
  ``three_joint_arm`` when the preset has them; full protocol = ``eval_repeats`` repeats of all
  ordered pairs, at most ``max_pairs_per_task`` per task.
- ``none_of_the_above`` (last; ``none_test``, default on for preset B): the held-out videos
  again, but each target is a video of ANOTHER task: the demo's task with one goal replaced by a
  colour that the demo shows and never reaches (its distractor, see ``unseen_goal_pairs``). The
  target snippets of that goal get label -1 (it is outside the demo's classes), the others keep
  the demo's local labels. ``eval_repeats`` repeats, at most ``none_max_pairs_per_task`` pairs
  per demo task. ``none_val_dataloader()`` gives the same kind of episodes on the validation
  videos (``val_repeats``, ``val_max_pairs_per_task``), so that a model can choose its "none"
  threshold without looking at a test video.

Held-out split: a task with ``n >= min_heldout_per_task + 2`` videos holds out
``max(min_heldout_per_task, round(heldout_fraction * n))`` of them (keeping >= 2 for training
episodes). Tasks with fewer videos (preset C: 3 per task) cannot keep both, so a random subset of
them, sized to hold out ``heldout_fraction`` of their videos, holds out ``min_heldout_per_task``
videos each (keeping 1 training video: snippets for the classifier, no training episode) and
the others keep all theirs for training. A task of ``min_heldout_per_task`` videos or fewer keeps
them all for training. The split does not depend on
``train_sampling``, so the classifier and meta-learning columns test on the same pairs. It is drawn
from ``split_seed`` (None: ``seed``), so that a run of another seed can keep an earlier run's split
(a MAML seed started from a classifier's weights, ``model.init_from``, which warns where the two
runs' splits differ: the classifier may have trained on this run's held-out videos).
"""

from __future__ import annotations

import math
from functools import partial

import logging
from typing import Any, Sequence

import lightning as L
import numpy as np
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from lfo.data import reacher_videos
from lfo.errors import LfoInputError
from lfo.data.episodes import (
    CHANNEL_ORDERS,
    EpisodeDataset,
    EpochSampler,
    EvaluationDataset,
    EvaluationPair,
    ShuffledEpochSampler,
    SnippetDataset,
    SnippetVideo,
    batches_done_this_epoch,
    collate_episodes,
    collate_snippets,
    evaluation_pairs,
    sample_pairs,
)
from lfo.data.target_recoloring import TargetRecoloring, VideoScene

log = logging.getLogger(__name__)

TRAIN_SAMPLINGS = ("episodes", "snippets")
TRAIN_SPLIT = "train"
# test set name -> store split; "same_task" is the held-out part of the train split
TEST_SPLITS = {
    "same_task": TRAIN_SPLIT,
    "unseen_task": "test_unseen",
    "bad_policy_arm": "test_bad_policy",
    "three_joint_arm": "test_three_joint",
}
MIN_TRAIN_PER_TASK = 2  # an episode needs two distinct videos of a task
NONE_TEST_SET = "none_of_the_above"
# the metric prefix (and loaded name) of the validation set over unused colours
UNSEEN_VAL_SET = "val_unseen"
# its generator seed is the preset's plus this, so that its scenes are not the training split's
UNSEEN_VAL_SEED_OFFSET = 1000
# random stream of the none-of-the-above pairs (episodes.py uses 0: training, 1: evaluation)
_NONE_STREAM = 3


def split_heldout(
    task_ids: Sequence[int], heldout_fraction: float, min_heldout: int, rng: np.random.Generator
) -> tuple[list[int], list[int]]:
    """Indices of the training and the held-out videos (see the module docstring)."""
    by_task: dict[int, list[int]] = {}
    for i, task in enumerate(task_ids):
        by_task.setdefault(int(task), []).append(i)
    train, heldout = [], []
    small = []
    for task, videos in sorted(by_task.items()):
        videos = list(rng.permutation(videos))
        if len(videos) >= min_heldout + MIN_TRAIN_PER_TASK:
            n_held = min(max(min_heldout, round(heldout_fraction * len(videos))), len(videos) - MIN_TRAIN_PER_TASK)
            heldout += videos[:n_held]
            train += videos[n_held:]
        elif len(videos) > min_heldout:  # one video left to train on; a task held out whole was never trained
            small.append(videos)
        else:
            train += videos
    if small:
        n_videos = sum(len(v) for v in small)
        n_tasks = min(len(small), max(1, round(heldout_fraction * n_videos / min_heldout)))
        chosen = set(rng.choice(len(small), size=n_tasks, replace=False).tolist())
        for k, videos in enumerate(small):
            n_held = min_heldout if k in chosen else 0
            heldout += videos[:n_held]
            train += videos[n_held:]
    return sorted(int(i) for i in train), sorted(int(i) for i in heldout)


def split_validation(task_ids: Sequence[int], per_task: int, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Move ``per_task`` videos of every task that keeps >= 2 for training into a validation set."""
    by_task: dict[int, list[int]] = {}
    for i, task in enumerate(task_ids):
        by_task.setdefault(int(task), []).append(i)
    train, val = [], []
    for task, videos in sorted(by_task.items()):
        videos = list(rng.permutation(videos))
        n_val = per_task if len(videos) >= per_task + MIN_TRAIN_PER_TASK else 0
        val += videos[:n_val]
        train += videos[n_val:]
    return sorted(int(i) for i in train), sorted(int(i) for i in val)


def unseen_goal_pairs(
    task_ids: Sequence[int],
    shown_colors: Sequence[Sequence[int]],
    task_classes: dict[int, tuple[int, ...]],
    repeats: int,
    max_pairs_per_task: int,
    seed: int,
) -> list[EvaluationPair]:
    """Evaluation pairs whose target reaches a goal the demo never reaches.

    Videos ``i`` are described by their task and the colours they show (goals and distractors).
    The target of demo ``d`` is a video of a task that shares all but one goal with ``d``'s task
    and whose remaining goal is one of the colours ``d`` shows without reaching (a distractor:
    preset B shows 1, A and C 2). The class order is a random permutation of the DEMO's task, so
    ``make_episode`` labels the target's extra goal -1. Per repeat ``r`` (random stream
    ``(seed, 3, r)``) and demo task: all such ordered pairs, at most ``max_pairs_per_task``.
    """
    task_ids = [int(t) for t in task_ids]
    goals_of = {task: set(classes) for task, classes in task_classes.items()}
    videos_of_task: dict[int, list[int]] = {}
    for i, task in enumerate(task_ids):
        videos_of_task.setdefault(task, []).append(i)
    candidates: dict[int, list[tuple[int, int]]] = {}
    for task, demos in sorted(videos_of_task.items()):
        goals = goals_of[task]
        for demo in demos:
            distractors = set(int(c) for c in shown_colors[demo]) - goals
            for other, targets in sorted(videos_of_task.items()):
                extra = goals_of[other] - goals
                # tasks have n_way goals each: one extra goal means all the others are shared
                if other != task and len(extra) == 1 and extra <= distractors:
                    candidates.setdefault(task, []).extend((demo, target) for target in targets)
    return sample_pairs(candidates, task_classes, repeats, max_pairs_per_task, seed, _NONE_STREAM)


def _check_fraction(key: str, value: Any, meaning: str) -> None:
    """``data.<key>`` is a number in [0, 1] (0: off)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0.0 <= value <= 1.0:
        raise LfoInputError(f"data.{key}: expected {meaning}, a number in [0, 1] (0: off), got {value!r}")


class ReacherDataModule(L.LightningDataModule):
    def __init__(
        self,
        data_dir: str = "data",
        preset: str = "a",
        videos_per_task: int | None = None,
        seed: int = 0,
        split_seed: int | None = None,
        train_sampling: str = "episodes",
        meta_batch_size: int = 4,
        episodes_per_epoch: int = 1000,
        snippet_batch_size: int = 32,
        eval_batch_size: int = 4,
        snippet_length: int = 16,
        snippet_stride: int = 8,
        drop_mixed_windows: bool = True,
        heldout_fraction: float = 0.2,
        min_heldout_per_task: int = 2,
        eval_repeats: int = 3,
        max_pairs_per_task: int = 100,
        val_repeats: int = 1,
        val_max_pairs_per_task: int = 20,
        val_videos_per_task: int = 4,
        num_workers: int = 0,
        dataset_overrides: dict | None = None,
        augment: bool = False,
        hue_augment: bool = False,
        channel_permute: bool = False,
        color_mix: float = 0.0,
        recolor_targets: float = 0.0,
        recolor_close_goals: float = 0.0,
        recolor_min_saturation: float = 1.0,
        none_test: bool | None = None,
        none_max_pairs_per_task: int = 25,
        unseen_val_colors: Sequence[int] | None = None,
        unseen_val_videos_per_task: int = 10,
    ):
        super().__init__()
        # plain containers: datamodule hparams go into checkpoints, loaded with weights_only=True
        if isinstance(dataset_overrides, DictConfig):
            dataset_overrides = OmegaConf.to_container(dataset_overrides, resolve=True)
        if OmegaConf.is_config(unseen_val_colors):
            unseen_val_colors = OmegaConf.to_container(unseen_val_colors, resolve=True)
        self.save_hyperparameters()
        self._check_arguments()
        self.preset_cfg = self._preset_cfg()
        # the full generating config (preset defaults + preset_cfg)
        self.dataset_cfg = reacher_videos.resolve_config(self.preset_cfg)
        self.unseen_val_cfg = self._unseen_val_cfg()
        if self.hparams.recolor_targets > 0:  # before any video is loaded: an episode shows at least n_shown colours
            self._recoloring([], self.dataset_cfg["n_shown"])
            if self.hparams.hue_augment or self.hparams.channel_permute or self.hparams.color_mix > 0:
                log.warning("data.recolor_targets with a colour transform of the whole frame (hue_augment, "
                            "channel_permute or color_mix): the transform can move the drawn hues onto held-out ones")
        # loaded name -> (generating config, split of its store)
        self._sources = {split: (self.preset_cfg, split) for split in self._split_names}
        if self.unseen_val_cfg is not None:
            self._sources[UNSEEN_VAL_SET] = (self.unseen_val_cfg, TRAIN_SPLIT)
        self._stores: dict[str, reacher_videos.VideoStore] = {}
        self._videos: dict[str, list[SnippetVideo]] = {}
        self._tasks: dict[str, dict[int, tuple[int, ...]]] = {}
        self.train_videos: list[SnippetVideo] = []
        self.heldout_videos: list[SnippetVideo] = []
        self.val_videos: list[SnippetVideo] = []
        self._shown_colors: dict[str, list[tuple[int, ...]]] = {}  # per split, per video
        self._scenes: dict[int, VideoScene] = {}  # id(video) -> its scene, for recolor_targets
        # a None default switches the none_of_the_above test set on for preset B (its distractor)
        self.none_test = bool(none_test) if none_test is not None else str(preset).upper() == "B"
        # known from the config alone: the module may ask before setup
        self.test_set_names = [name for name, split in TEST_SPLITS.items() if split in self._split_names]
        if self.none_test:
            self.test_set_names.append(NONE_TEST_SET)

    # what decides the training videos (through the generating config), which of them are held out
    # for testing or taken for validation (where "auto" settings are chosen before a test), and the
    # snippets the net reads: split_signature() reads these alone
    # (both seed and split_seed: the split is drawn from split_seed, or from seed where that is None)
    _video_settings = ("preset", "videos_per_task", "dataset_overrides")
    # compared by their own values (the videos by their generating config, the seeds as the split seed in use)
    _compared_as_given = ("heldout_fraction", "min_heldout_per_task", "val_videos_per_task", "snippet_length",
                          "snippet_stride", "drop_mixed_windows")
    split_settings = _video_settings + ("seed", "split_seed") + _compared_as_given

    @property
    def split_seed(self) -> int:
        """The seed of the held-out and validation split: ``split_seed``, or ``seed`` where it is None."""
        return self.hparams.seed if self.hparams.split_seed is None else self.hparams.split_seed

    def split_signature(self) -> dict[str, Any]:
        """The split settings' values, an evaluation must match the checkpoint's (runs.check_evaluation_data);
        the video settings as the training split's generating config, without the test-only splits'
        settings and storage (so that spellings of the same videos compare equal)."""
        training_videos = {k: v for k, v in self.dataset_cfg.items()
                           if not k.startswith(("unseen_", "extra_test")) and k != "compression"}
        videos_key = f"the training videos ({', '.join(f'data.{k}' for k in self._video_settings)})"
        return {videos_key: training_videos, "data.split_seed": self.split_seed,
                **{f"data.{k}": self.hparams[k] for k in self._compared_as_given}}

    @classmethod
    def from_checkpoint(cls, checkpoint: dict, **overrides) -> "ReacherDataModule":
        """The datamodule a Lightning checkpoint (loaded dict) was trained with, so the same dataset
        files and splits, with ``overrides`` (e.g. ``data_dir`` on another machine) on top."""
        if "datamodule_hyper_parameters" not in checkpoint:
            raise LfoInputError("this checkpoint holds no datamodule_hyper_parameters: it was not trained by train.py "
                             "with a ReacherDataModule")
        return cls(**{**checkpoint["datamodule_hyper_parameters"], **overrides})

    # ------------------------------------------------------------------------------------------
    # arguments, checked before any work

    def _check_arguments(self) -> None:
        hp = self.hparams
        if hp.train_sampling not in TRAIN_SAMPLINGS:
            raise LfoInputError(f"data.train_sampling: expected one of {TRAIN_SAMPLINGS}, got {hp.train_sampling!r}")
        at_least = {
            "meta_batch_size": 1, "episodes_per_epoch": 1, "snippet_batch_size": 1, "eval_batch_size": 1,
            "snippet_length": 1, "snippet_stride": 1, "eval_repeats": 1, "max_pairs_per_task": 1,
            "val_repeats": 1, "val_max_pairs_per_task": 1, "num_workers": 0, "min_heldout_per_task": 2,
            "val_videos_per_task": 0, "none_max_pairs_per_task": 1, "unseen_val_videos_per_task": 2,
        }
        for key, minimum in at_least.items():
            value = hp[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise LfoInputError(f"data.{key}: expected an integer >= {minimum}, got {value!r}")
        if hp.split_seed is not None and (isinstance(hp.split_seed, bool) or not isinstance(hp.split_seed, int)
                                          or hp.split_seed < 0):
            raise LfoInputError(f"data.split_seed: expected an integer >= 0 or null (null: data.seed), got {hp.split_seed!r}")
        if hp.videos_per_task is not None and (not isinstance(hp.videos_per_task, int) or hp.videos_per_task < 2):
            raise LfoInputError(f"data.videos_per_task: expected null or an integer >= 2, got {hp.videos_per_task!r}")
        if hp.none_test is not None and not isinstance(hp.none_test, bool):
            raise LfoInputError(f"data.none_test: expected true, false or null (on for preset b), got {hp.none_test!r}")
        if hp.hue_augment and hp.train_sampling != "episodes":
            raise LfoInputError("data.hue_augment: turns the colours of whole episodes, which keeps the demo's step labels "
                             "but not a classifier's colour labels; it needs data.train_sampling=episodes, got "
                             f"{hp.train_sampling!r}")
        if not isinstance(hp.color_mix, (int, float)) or isinstance(hp.color_mix, bool) or not 0.0 <= hp.color_mix < 1.0:
            raise LfoInputError(f"data.color_mix: expected a number in [0, 1) (0: off), got {hp.color_mix!r}")
        _check_fraction("recolor_targets", hp.recolor_targets, "the fraction of episodes recoloured")
        if hp.recolor_targets > 0 and hp.train_sampling != "episodes":
            raise LfoInputError("data.recolor_targets: repaints the targets of whole episodes, which keeps the demo's step "
                             "labels but not a classifier's colour labels; it needs data.train_sampling=episodes, got "
                             f"{hp.train_sampling!r}")
        _check_fraction("recolor_close_goals", hp.recolor_close_goals, "the fraction of recoloured episodes given close goal hues")
        saturation = hp.recolor_min_saturation
        if not isinstance(saturation, (int, float)) or isinstance(saturation, bool) or not 0.0 < saturation <= 1.0:
            raise LfoInputError(f"data.recolor_min_saturation: expected the lowest saturation factor, a number in (0, 1] "
                             f"(1: off), got {saturation!r}")
        for key, on in (("recolor_close_goals", hp.recolor_close_goals > 0), ("recolor_min_saturation", saturation < 1.0)):
            if on and hp.recolor_targets <= 0:
                raise LfoInputError(f"data.{key}={hp[key]} acts on recoloured episodes only; set data.recolor_targets above 0 too")
        if not 0.0 <= hp.heldout_fraction < 1.0:
            raise LfoInputError(f"data.heldout_fraction: expected a number in [0, 1), got {hp.heldout_fraction!r}")

    def _preset_cfg(self) -> dict[str, Any]:
        """The generating config (validated by ``reacher_videos.resolve_config``: colours vs
        goals, counts), with the snippet sizes checked against the shortest possible videos."""
        hp = self.hparams
        preset = str(hp.preset).upper()
        if preset not in reacher_videos.PRESETS:
            known = sorted(p.lower() for p in reacher_videos.PRESETS)
            raise LfoInputError(f"data.preset: expected one of {known}, got {hp.preset!r}")
        preset_cfg = {"preset": preset}
        if hp.videos_per_task is not None:  # both splits; dataset_overrides can still tell them apart
            preset_cfg.update(videos_per_task=hp.videos_per_task, unseen_videos_per_task=hp.videos_per_task)
        preset_cfg.update(hp.dataset_overrides or {})
        try:
            config = reacher_videos.resolve_config(preset_cfg)
        except ValueError as error:
            raise LfoInputError(f"data (preset {hp.preset!r}, dataset_overrides): {error}") from error
        # a demo is rejected when a subtask lasts short_subtask_frames or fewer
        shortest_subtask = config["short_subtask_frames"] + 1
        shortest_video = config["task_length"] * shortest_subtask
        if hp.snippet_length > shortest_video:
            raise LfoInputError(
                f"data.snippet_length={hp.snippet_length} is longer than the shortest video of preset "
                f"{hp.preset!r} ({shortest_video} frames)"
            )
        if hp.drop_mixed_windows and hp.snippet_length + hp.snippet_stride - 1 > shortest_subtask:
            raise LfoInputError(
                f"data.snippet_length + data.snippet_stride - 1 = {hp.snippet_length + hp.snippet_stride - 1} exceeds "
                f"the shortest subtask ({shortest_subtask} frames): with drop_mixed_windows it could get no snippet"
            )
        self._split_names = [plan["split"] for plan in reacher_videos.split_plans(config)]
        return preset_cfg

    def _unseen_val_cfg(self) -> dict[str, Any] | None:
        """The generating config of the ``val_unseen`` set: the preset's, over ``unseen_val_colors``
        (every pair/triple of them), with no test split; None when off."""
        hp = self.hparams
        if hp.unseen_val_colors is None or len(hp.unseen_val_colors) == 0:
            return None
        colors = list(hp.unseen_val_colors)
        if any(isinstance(c, bool) or not isinstance(c, int) for c in colors):
            raise LfoInputError(f"data.unseen_val_colors: expected a list of colour ids, got {colors!r}")
        config = self.dataset_cfg
        used = {"colors": config["colors"], **self._test_colors()}
        for key, ids in used.items():
            overlap = sorted(set(colors) & set(ids))
            if overlap:
                raise LfoInputError(
                    f"data.unseen_val_colors: {overlap} are in preset {hp.preset!r}'s {key} {list(ids)}; a validation "
                    "set over unseen colours must use colours that no training or test split uses"
                )
        n_tasks = config["n_tasks"]
        if n_tasks is not None and n_tasks >= math.comb(len(colors), config["task_length"]):
            n_tasks = None
        unseen_val_cfg = {
            # as many tasks as the preset's splits have; null (all pairs/triples) when there are
            # fewer combinations, which choose_tasks would take anyway, so the file's hash is canonical
            **self.preset_cfg, "colors": colors, "n_tasks": n_tasks, "videos_per_task": hp.unseen_val_videos_per_task,
            "unseen_colors": [], "unseen_videos_per_task": 0, "extra_test_videos_per_task": 0,
            "seed": config["seed"] + UNSEEN_VAL_SEED_OFFSET,
        }
        try:
            reacher_videos.resolve_config(unseen_val_cfg)
        except ValueError as error:
            raise LfoInputError(f"data.unseen_val_colors={colors}: {error}") from error
        if hp.hue_augment or hp.channel_permute:
            log.warning(
                "data.unseen_val_colors with data.%s: the augmented training episodes show colours beyond the "
                "training ones, so val_unseen/* measures tasks over colours training may have shown (hue_augment: "
                "any hue; channel_permute: the training colours with their channels reordered)",
                "hue_augment" if hp.hue_augment else "channel_permute",
            )
        return unseen_val_cfg

    # ------------------------------------------------------------------------------------------
    # data

    def prepare_data(self) -> None:
        for config in [self.preset_cfg] + ([self.unseen_val_cfg] if self.unseen_val_cfg is not None else []):
            reacher_videos.ensure_dataset(config, self.hparams.data_dir)

    def _open_store(self, name: str = TRAIN_SPLIT) -> reacher_videos.VideoStore:
        """The store that holds the loaded name's videos."""
        config, _ = self._sources[name]
        key = reacher_videos.dataset_path(config, self.hparams.data_dir).name
        if key not in self._stores:
            self._stores[key] = reacher_videos.VideoStore(reacher_videos.ensure_dataset(config, self.hparams.data_dir))
        return self._stores[key]

    def _load(self, name: str) -> list[SnippetVideo]:
        """A split's videos as snippet sequences, loaded once (``name``: a split of the preset's
        store, or ``val_unseen``)."""
        if name not in self._videos:
            store = self._open_store(name)
            split = self._sources[name][1]
            hp = self.hparams
            n_joints = self.dataset_cfg["n_joints"]
            videos, shown = [], []
            for i, video in enumerate(store.load(split)):
                if len(video.labels) < hp.snippet_length:
                    raise ValueError(
                        f"{store.path}: video {i} of split {split!r} ({name}) has {len(video.labels)} frames, fewer than "
                        f"data.snippet_length={hp.snippet_length}"
                    )
                seq = SnippetVideo.from_frames(
                    video.frames, video.labels, video.task_id, hp.snippet_length, hp.snippet_stride, hp.drop_mixed_windows
                )
                if len(seq) == 0:
                    raise ValueError(
                        f"{store.path}: video {i} of split {split!r} ({name}) gives no snippet of {hp.snippet_length} frames "
                        "with a single label; lower data.snippet_length or set data.drop_mixed_windows=false"
                    )
                videos.append(seq)
                shown.append(tuple(int(c) for c in video.colors))
                if hp.recolor_targets > 0 and name == TRAIN_SPLIT:
                    self._scenes[id(seq)] = VideoScene.from_states(video.states, video.colors, n_joints)
            self._videos[name] = videos
            self._shown_colors[name] = shown
            self._tasks[name] = {int(t): tuple(sorted(c)) for t, c in store.tasks(split).items()}
            log.info("loaded %r: %d videos, %d snippets", name, len(videos), sum(len(v) for v in videos))
        return self._videos[name]

    def setup(self, stage: str | None = None) -> None:
        videos = self._load(TRAIN_SPLIT)
        if not self.train_videos:
            rng = np.random.default_rng((self.split_seed, 2))
            train, heldout = split_heldout(
                [v.task_id for v in videos], self.hparams.heldout_fraction, self.hparams.min_heldout_per_task, rng
            )
            if not heldout:
                raise ValueError(
                    "no meta-train task has enough videos to hold out "
                    f"{self.hparams.min_heldout_per_task} for evaluation: raise data.videos_per_task"
                )
            self.heldout_videos = [videos[i] for i in heldout]
            self.train_videos, self.val_videos = self._validation_split([videos[i] for i in train], rng)
            if self.none_test and not self._none_pairs(self.heldout_videos, 1, 1):
                raise ValueError(
                    f"data.none_test: no held-out video of preset {self.hparams.preset!r} has a partner task (the demo's "
                    "task with one goal replaced by a colour the demo shows, unreached): use more tasks "
                    "(data.dataset_overrides.n_tasks) or set data.none_test=false"
                )

    def _validation_split(self, train: list[SnippetVideo], rng) -> tuple[list[SnippetVideo], list[SnippetVideo]]:
        """Validation videos taken from the training part, so that choosing a checkpoint by
        val/miou never looks at the same_task test videos (0: validate on those, as the original)."""
        per_task = self.hparams.val_videos_per_task
        if per_task > 0:
            kept, val = split_validation([v.task_id for v in train], per_task, rng)
            if val:
                return [train[i] for i in kept], [train[i] for i in val]
            log.warning(
                "no meta-train task keeps %d training videos after holding out %d for validation: "
                "validating on the held-out (same_task) videos, as the original did", MIN_TRAIN_PER_TASK, per_task,
            )
        return train, self.heldout_videos

    def _none_pairs(self, videos: list[SnippetVideo], repeats: int, max_pairs: int) -> list[EvaluationPair]:
        """``unseen_goal_pairs`` of some videos of the train split (held-out or validation)."""
        position = {id(v): i for i, v in enumerate(self._videos[TRAIN_SPLIT])}
        shown = [self._shown_colors[TRAIN_SPLIT][position[id(v)]] for v in videos]
        return unseen_goal_pairs(
            [v.task_id for v in videos], shown, self.train_task_classes, repeats, max_pairs, self.hparams.seed
        )

    @property
    def train_task_classes(self) -> dict[int, tuple[int, ...]]:
        return self._tasks[TRAIN_SPLIT]

    def unseen_val_set(self) -> tuple[list[SnippetVideo], dict[int, tuple[int, ...]]]:
        """The ``val_unseen`` videos (loaded once) and their tasks' colours; needs ``unseen_val_colors``."""
        if self.unseen_val_cfg is None:
            raise ValueError("no val_unseen set: set data.unseen_val_colors")
        return self._load(UNSEEN_VAL_SET), self._tasks[UNSEEN_VAL_SET]

    @property
    def train_classes(self) -> list[int]:
        """The colour ids of the meta-train tasks; the classifier's class c is ``train_classes[c]``
        (under ``channel_permute``: ``permuted_colors[c]``, see ``permuted_labels``)."""
        return sorted({c for classes in self.train_task_classes.values() for c in classes})

    @property
    def permuted_colors(self) -> list[tuple[float, float, float]]:
        """Under ``channel_permute`` with the classifier's snippets: the distinct RGB colours that
        the training colours become under the 6 channel orders (the classes it learns); else []."""
        return self._permuted_classes()[0]

    @property
    def permuted_labels(self) -> np.ndarray | None:
        """(training colours, 6): the class of each training colour under each channel order."""
        return self._permuted_classes()[1]

    def _permuted_classes(self) -> tuple[list[tuple[float, float, float]], np.ndarray | None]:
        if not (self.hparams.channel_permute and self.hparams.train_sampling == "snippets"):
            return [], None
        from lfo.envs.colors import color_rgb

        colors: list[tuple[float, float, float]] = []
        labels = np.zeros((len(self.train_classes), len(CHANNEL_ORDERS)), dtype=np.int64)
        for c, color_id in enumerate(self.train_classes):
            rgb = color_rgb(color_id)
            for o, order in enumerate(CHANNEL_ORDERS):
                permuted = tuple(round(rgb[channel], 6) for channel in order)
                if permuted not in colors:
                    colors.append(permuted)
                labels[c, o] = colors.index(permuted)
        return colors, labels

    @property
    def n_train_classes(self) -> int:
        """The classifier's classes: the training colours, or what they become under channel_permute."""
        return len(self.permuted_colors) or len(self.train_classes)

    @property
    def n_way(self) -> int:
        """Classes per episode (the number of goals of a task)."""
        sizes = {len(c) for c in self.train_task_classes.values()}
        if len(sizes) != 1:
            raise ValueError(f"meta-train tasks of different sizes {sorted(sizes)}; episodes need one n_way")
        return sizes.pop()

    # ------------------------------------------------------------------------------------------
    # loaders

    def _loader(self, dataset, **kwargs) -> DataLoader:
        workers = self.hparams.num_workers
        return DataLoader(dataset, num_workers=workers, persistent_workers=workers > 0, **kwargs)

    def train_dataloader(self) -> DataLoader:
        hp = self.hparams
        if hp.train_sampling == "snippets":
            dataset = SnippetDataset(self.train_videos, self.train_classes, augment=hp.augment, seed=hp.seed,
                                     permuted_labels=self.permuted_labels, color_mix=hp.color_mix)
            drop_last = len(dataset) >= hp.snippet_batch_size
            # each epoch's order from (seed, epoch); resumed mid-epoch (ckpt_path=, Lightning has
            # restored its loop counters), it skips the snippets its epoch already used
            sampler = ShuffledEpochSampler(len(dataset), hp.seed).skip_batches(
                batches_done_this_epoch(self.trainer), hp.snippet_batch_size, drop_last)
            return self._loader(
                dataset, batch_size=hp.snippet_batch_size, sampler=sampler, drop_last=drop_last,
                collate_fn=partial(collate_snippets, as_float=False),
            )
        dataset = EpisodeDataset(
            self.train_videos, hp.episodes_per_epoch, hp.seed, self.train_task_classes, augment=hp.augment,
            hue_shift=hp.hue_augment, channel_permute=hp.channel_permute, color_mix=hp.color_mix,
            recolor=self.target_recoloring(),
        )
        # resumed mid-epoch, the episodes its epoch already used are skipped
        sampler = EpochSampler(len(dataset)).skip_batches(batches_done_this_epoch(self.trainer), hp.meta_batch_size,
                                                          drop_last=False)
        return self._loader(dataset, batch_size=hp.meta_batch_size, sampler=sampler, collate_fn=partial(collate_episodes, as_float=False))

    def _test_colors(self) -> dict[str, list[int]]:
        """The test splits' colours by config key: ``unseen_colors``, and ``extra_test_colors`` when
        the preset generates its extra test splits."""
        config = self.dataset_cfg
        colors = {"unseen_colors": list(config["unseen_colors"])}
        if config["extra_tests"] and config["extra_test_videos_per_task"] > 0:
            colors["extra_test_colors"] = list(config["extra_test_colors"])
        return colors

    def _recoloring(self, scenes: list[VideoScene], max_colors: int) -> TargetRecoloring:
        """``recolor_targets``' recolouring; no hue near a test colour or ``unseen_val_colors``."""
        hp = self.hparams
        config = self.dataset_cfg
        held_out = [c for colors in self._test_colors().values() for c in colors] + list(hp.unseen_val_colors or [])
        try:
            return TargetRecoloring(
                scenes, held_out, hp.recolor_targets,
                {"n_targets": config["n_shown"], "n_joints": config["n_joints"], "image_size": config["image_size"]},
                max_colors=max_colors, close_goals=hp.recolor_close_goals, min_saturation=hp.recolor_min_saturation,
            )
        except ValueError as error:
            raise ValueError(f"data.recolor_targets={hp.recolor_targets} with preset {hp.preset!r}: {error}") from error

    def target_recoloring(self) -> TargetRecoloring | None:
        """``recolor_targets``' recolouring of the training episodes (None when off): no hue within
        10° of a colour of the test splits or of ``unseen_val_colors`` is drawn."""
        hp = self.hparams
        if hp.recolor_targets <= 0:
            return None
        scenes = [self._scenes[id(v)] for v in self.train_videos]
        # an episode pairs two videos of one task: at most the colours its videos show together
        colors_of_task: dict[int, set[int]] = {}
        for video, scene in zip(self.train_videos, scenes):
            colors_of_task.setdefault(video.task_id, set()).update(scene.color_ids)
        recoloring = self._recoloring(scenes, max(len(c) for c in colors_of_task.values()))
        log.info("data.recolor_targets=%g (close goal hues in %g of them, saturation factor from %g): %.0f%% of the hue "
                 "circle may be drawn (held-out hues %s)", hp.recolor_targets, hp.recolor_close_goals,
                 hp.recolor_min_saturation, 100 * recoloring.allowed_fraction, recoloring.held_out_hues.round(0).tolist())
        return recoloring

    def _evaluation_loader(self, videos, task_classes, repeats: int, max_pairs: int) -> DataLoader:
        pairs = evaluation_pairs(videos, repeats, max_pairs, self.hparams.seed, task_classes)
        return self._loader(
            EvaluationDataset(videos, pairs), batch_size=self.hparams.eval_batch_size, collate_fn=partial(collate_episodes, as_float=False)
        )

    def _episode_loader(self, dataset) -> DataLoader:
        return self._loader(dataset, batch_size=self.hparams.eval_batch_size, collate_fn=partial(collate_episodes, as_float=False))

    def none_val_dataloader(self) -> DataLoader | None:
        """Validation episodes whose target reaches a goal the demo never does (label -1), for
        choosing a "none of the above" threshold; None when ``none_test`` is off."""
        if not self.none_test:
            return None
        if self.val_videos is self.heldout_videos:
            log.warning(
                "validation uses the held-out videos (data.val_videos_per_task): a threshold chosen on "
                "none_val_dataloader() has seen the videos of the %s test set", NONE_TEST_SET,
            )
        hp = self.hparams
        pairs = self._none_pairs(self.val_videos, hp.val_repeats, hp.val_max_pairs_per_task)
        return self._episode_loader(EvaluationDataset(self.val_videos, pairs))

    @property
    def val_set_names(self) -> list[str]:
        """The metric prefix of each validation loader, in ``val_dataloader()``'s order."""
        return ["val"] + ([UNSEEN_VAL_SET] if self.unseen_val_cfg is not None else [])

    def val_dataloader(self) -> DataLoader | list[DataLoader]:
        hp = self.hparams
        same = self._evaluation_loader(self.val_videos, self.train_task_classes, hp.val_repeats, hp.val_max_pairs_per_task)
        if self.unseen_val_cfg is None:
            return same
        unseen = self._evaluation_loader(*self.unseen_val_set(), hp.val_repeats, hp.val_max_pairs_per_task)
        return [same, unseen]

    def test_dataloader(self) -> list[DataLoader]:
        hp = self.hparams
        loaders = []
        for name in self.test_set_names:
            if name == NONE_TEST_SET:
                pairs = self._none_pairs(self.heldout_videos, hp.eval_repeats, hp.none_max_pairs_per_task)
                loaders.append(self._episode_loader(EvaluationDataset(self.heldout_videos, pairs)))
                continue
            if name == "same_task":
                videos, classes = self.heldout_videos, self.train_task_classes
            else:
                split = TEST_SPLITS[name]
                videos, classes = self._load(split), self._tasks[split]
            loaders.append(self._evaluation_loader(videos, classes, hp.eval_repeats, hp.max_pairs_per_task))
        return loaders
