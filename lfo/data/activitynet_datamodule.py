"""LightningDataModule of the ActivityNet pseudo-task experiment (``data=activitynet``).

- Classes: the activities of the annotations, split deterministically (``split_seed``) into
  meta-train (``meta_train_fraction``, 80 %) and meta-test classes; the split is written to
  ``<output_dir>/class_split.json`` and logged.
- train: pseudo-task episodes of meta-train classes from the ``training`` subset, or, with
  ``train_sampling: snippets`` (the classifier baseline), labelled sequences with global class ids.
- val: fixed episodes of meta-train classes from the ``validation`` subset -> ``val/miou``, ``val/acc``.
- test: fixed episodes of meta-test classes (from ``test_subsets``) -> ``test/miou``, ``test/acc``;
  with ``test_on_validation`` also the validation episodes again under the full protocol
  (``eval_repeats`` repeats) -> ``test/miou_validation``, ``test/acc_validation`` (panel D's two rows).

``synthetic_dir`` (``data=activitynet_synthetic``) writes a small file pair in the official layout
there once and then reads it exactly like the real files.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import lightning as L
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from lfo.data.activitynet import (
    INDEXED_SUBSETS,
    ActivityNetDataError,
    ActivityNetFeatures,
    LabelledSequenceDataset,
    PseudoTaskDataset,
    SegmentPool,
    resolve_paths,
    split_classes,
)
from lfo.data.activitynet_synthetic import SyntheticSpec, ensure_synthetic_activitynet
from lfo.data.episodes import EpochSampler, batches_done_this_epoch, collate_episodes
from lfo.errors import LfoInputError
from lfo.runs import atomic_write_text

log = logging.getLogger(__name__)

TRAIN_SAMPLINGS = ("episodes", "snippets")


class ActivityNetDataModule(L.LightningDataModule):
    def __init__(
        self,
        features_path: str | None = None,
        annotations_path: str | None = None,
        synthetic_dir: str | None = None,
        synthetic_spec: dict | None = None,
        n_way: int = 5,
        feature_stride: int = 1,
        max_segment_len: int | None = None,
        meta_train_fraction: float = 0.8,
        split_seed: int = 0,
        n_classes: int | None = None,
        train_sampling: str = "episodes",
        batch_size: int = 4,
        train_episodes_per_epoch: int = 1000,
        segments_per_sequence: int = 5,
        val_episodes: int = 100,
        test_episodes: int = 100,
        eval_repeats: int = 3,
        eval_seed: int = 1234,
        test_subsets: tuple[str, ...] = ("training", "validation"),
        test_on_validation: bool = True,
        num_workers: int = 0,
        seed: int = 0,
        output_dir: str | None = None,
    ):
        super().__init__()
        if train_sampling not in TRAIN_SAMPLINGS:
            raise LfoInputError(f"data.train_sampling: expected one of {TRAIN_SAMPLINGS}, got {train_sampling!r}")
        # primitive hyper-parameters only: checkpoints load with weights_only=True
        if isinstance(synthetic_spec, DictConfig):
            synthetic_spec = OmegaConf.to_container(synthetic_spec)
        if not OmegaConf.is_list(test_subsets) and not isinstance(test_subsets, (list, tuple)) \
                or not test_subsets or not set(test_subsets) <= set(INDEXED_SUBSETS):
            raise ActivityNetDataError(f"data.test_subsets: expected a non-empty list of {INDEXED_SUBSETS}, "
                                       f"got {test_subsets!r}")
        test_subsets = [str(s) for s in test_subsets]
        if n_classes is not None and (isinstance(n_classes, bool) or not isinstance(n_classes, int) or n_classes < 2):
            raise ActivityNetDataError(f"data.n_classes: expected null (every class) or an integer >= 2, got {n_classes!r}")
        if max_segment_len is not None and (isinstance(max_segment_len, bool) or not isinstance(max_segment_len, int)
                                            or max_segment_len < 1):
            raise ActivityNetDataError(f"data.max_segment_len: expected null (whole segments) or an integer >= 1, "
                                       f"got {max_segment_len!r}")
        self.save_hyperparameters(logger=False)
        self.features: ActivityNetFeatures | None = None
        self.class_split: dict | None = None

    # what decides the meta-train / meta-test classes and the episodes' shape
    split_settings = ("synthetic_spec", "n_way", "feature_stride", "meta_train_fraction", "split_seed", "n_classes")

    def split_signature(self) -> dict:
        """The split settings' values: an evaluation must match the checkpoint's (runs.check_evaluation_data)."""
        return {f"data.{key}": self.hparams[key] for key in self.split_settings}

    @property
    def test_set_names(self) -> list[str]:
        # "" = the meta-test classes (test/miou, test/acc); "validation" = seen classes, new videos
        return ["", "validation"] if self.hparams.test_on_validation else [""]

    @property
    def n_train_classes(self) -> int | None:
        """Number of meta-train activities (the classifier baseline's head size), after setup."""
        return len(self.class_split["meta_train"]) if self.class_split else None

    def _synthetic_spec(self) -> SyntheticSpec:
        return SyntheticSpec(**(self.hparams.synthetic_spec or {}))

    def prepare_data(self) -> None:
        if self.hparams.synthetic_dir:
            ensure_synthetic_activitynet(self.hparams.synthetic_dir, self._synthetic_spec())

    def _paths(self) -> tuple[Path, Path]:
        if self.hparams.synthetic_dir:
            return ensure_synthetic_activitynet(self.hparams.synthetic_dir, self._synthetic_spec())
        return resolve_paths(self.hparams.features_path, self.hparams.annotations_path)

    def setup(self, stage: str | None = None) -> None:
        if self.features is not None:  # the index is built once, whatever the stages
            return
        hp = self.hparams
        self.features = ActivityNetFeatures(*self._paths(), feature_stride=hp.feature_stride)
        split = split_classes(self.features.class_names(), hp.meta_train_fraction, hp.split_seed, hp.n_classes)
        self.class_split = {
            "split_seed": hp.split_seed,
            "meta_train_fraction": hp.meta_train_fraction,
            "annotations_path": str(self.features.annotations_path),
            **split,
        }
        log.info(
            "ActivityNet class split (seed %d): %d meta-train, %d meta-test classes; meta-test: %s",
            hp.split_seed, len(split["meta_train"]), len(split["meta_test"]), ", ".join(split["meta_test"]),
        )
        if hp.output_dir:
            atomic_write_text(Path(hp.output_dir) / "class_split.json", json.dumps(self.class_split, indent=2) + "\n")

        segments = self.features.segments
        self.train_pool = SegmentPool(segments, split["meta_train"], ("training",))
        self.val_pool = SegmentPool(segments, split["meta_train"], ("validation",))
        self.test_pool = SegmentPool(segments, split["meta_test"], tuple(hp.test_subsets))
        common = {"n_way": hp.n_way, "max_segment_len": hp.max_segment_len}
        if hp.train_sampling == "episodes":
            self.train_set = PseudoTaskDataset(
                self.features, self.train_pool, hp.train_episodes_per_epoch, seed=hp.seed, **common
            )
        else:
            self.train_set = LabelledSequenceDataset(
                self.features, self.train_pool, split["meta_train"], hp.train_episodes_per_epoch,
                hp.segments_per_sequence, hp.max_segment_len, seed=hp.seed,
            )
        # validation during training: one draw; the test protocol repeats each set eval_repeats times
        self.val_set = PseudoTaskDataset(
            self.features, self.val_pool, hp.val_episodes, seed=hp.eval_seed, n_repeats=1, **common
        )
        self.test_sets = [
            PseudoTaskDataset(
                self.features, self.test_pool, hp.test_episodes, seed=hp.eval_seed + 1,
                n_repeats=hp.eval_repeats, **common,
            )
        ]
        if hp.test_on_validation:
            self.test_sets.append(
                PseudoTaskDataset(
                    self.features, self.val_pool, hp.val_episodes, seed=hp.eval_seed,
                    n_repeats=hp.eval_repeats, **common,
                )
            )

    def _loader(self, dataset, batch_size: int | None, train: bool = False) -> DataLoader:
        workers = self.hparams.num_workers
        return DataLoader(
            dataset,
            batch_size=batch_size,
            # training: new episodes every epoch (Lightning calls set_epoch), resumed mid-epoch where
            # the epoch stopped; evaluation: fixed order
            sampler=EpochSampler(len(dataset)).skip_batches(batches_done_this_epoch(self.trainer), batch_size or 1,
                                                            drop_last=False) if train else None,
            num_workers=workers,
            collate_fn=collate_episodes if batch_size is not None else None,
            persistent_workers=workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        if self.hparams.train_sampling == "snippets":
            return self._loader(self.train_set, batch_size=None, train=True)  # an item is one sequence
        return self._loader(self.train_set, self.hparams.batch_size, train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, 1)

    def test_dataloader(self) -> list[DataLoader]:
        return [self._loader(s, 1) for s in self.test_sets]

    def teardown(self, stage: str | None = None) -> None:
        if self.features is not None:
            self.features.close()
