"""ReacherDataModule on a tiny generated preset A (real pybullet videos), its configs, and the
classifier baseline trained and tested through it with a real Trainer."""

from pathlib import Path

import hydra
import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from lfo.data.episodes import CHANNEL_ORDERS
from lfo.data.reacher_datamodule import ReacherDataModule, split_heldout, split_validation
from lfo.models.classifier_module import ClassifierLocalizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# 3 of preset A's 6 colour pairs, 6 videos each (3 in test_unseen): 27 videos, ~5 000 frames.
# Per task: 2 held out (same_task), 2 validation, 2 training.
TINY = {
    "preset": "a", "videos_per_task": 6, "dataset_overrides": {"n_tasks": 3, "unseen_videos_per_task": 3},
    "val_videos_per_task": 2,
}




@pytest.fixture(scope="module")
def data_dir(request, tmp_path_factory):
    # pytest's cache survives between runs; ensure_dataset regenerates only if the config changed
    cache = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    return str(cache.mkdir("lfo_reacher_tiny") if cache is not None else tmp_path_factory.mktemp("lfo_reacher_tiny"))


def tiny(data_dir, **kwargs) -> ReacherDataModule:
    datamodule = ReacherDataModule(data_dir=data_dir, **{**TINY, **kwargs})
    datamodule.prepare_data()
    datamodule.setup("fit")
    return datamodule


def test_split_heldout_rules():
    rng = np.random.default_rng(0)
    tasks = [0] * 100 + [1] * 10 + [2] * 4 + [3] * 1
    train, heldout = split_heldout(tasks, 0.2, 2, rng)
    assert sorted(train + heldout) == list(range(len(tasks)))
    held_per_task = np.bincount([tasks[i] for i in heldout], minlength=4).tolist()
    assert held_per_task == [20, 2, 2, 0]  # 20 %, at least 2, always 2 left to train on
    # preset C: 3 videos per task cannot keep 2 + 2; 20 % of the videos come from whole tasks
    tasks = [t for t in range(30) for _ in range(3)]
    train, heldout = split_heldout(tasks, 0.2, 2, np.random.default_rng(0))
    held_tasks = np.bincount([tasks[i] for i in heldout], minlength=30)
    assert set(held_tasks.tolist()) == {0, 2} and held_tasks.sum() == round(0.2 * 90 / 2) * 2
    assert split_heldout(tasks, 0.2, 2, np.random.default_rng(0)) == (train, heldout)
    # 2 videos per task: holding 2 out would test a task that never trained, so none is held out
    assert split_heldout([t for t in range(6) for _ in range(2)], 0.2, 2, np.random.default_rng(0))[1] == []


def test_split_validation_keeps_two_training_videos():
    tasks = [0] * 10 + [1] * 5 + [2] * 3
    train, val = split_validation(tasks, 3, np.random.default_rng(0))
    assert sorted(train + val) == list(range(18))
    assert np.bincount([tasks[i] for i in val], minlength=3).tolist() == [3, 3, 0]


def test_validation_falls_back_to_the_heldout_videos(data_dir):
    # 6 per task - 2 held out leaves 4: not enough for 4 validation videos and 2 training ones
    dm = tiny(data_dir, val_videos_per_task=4)
    assert dm.val_videos is dm.heldout_videos and len(dm.train_videos) == 12
    original = tiny(data_dir, val_videos_per_task=0)
    assert original.val_videos is original.heldout_videos and len(original.train_videos) == 12


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"meta_batch_size": -1}, "data.meta_batch_size"),
        ({"num_workers": -2}, "data.num_workers"),
        ({"val_videos_per_task": -1}, "data.val_videos_per_task"),
        ({"train_sampling": "videos"}, "data.train_sampling"),
        ({"preset": "z"}, "data.preset"),
        ({"videos_per_task": 1}, "data.videos_per_task"),
        ({"snippet_length": 200}, "shortest video"),
        ({"snippet_length": 48}, "shortest subtask"),
        ({"dataset_overrides": {"task_length": 5}}, "task_length"),
        ({"dataset_overrides": {"colors": [0, 1, 2]}}, "colors"),
        ({"dataset_overrides": {"videos_per_tsak": 3}}, "unknown reacher dataset keys"),
        ({"unseen_val_colors": [4, 8, 9, 10]}, r"unseen_val_colors: \[4\] are in preset 'a''s unseen_colors"),
        ({"unseen_val_colors": [8, 9]}, r"unseen_val_colors=\[8, 9\].*at least n_shown"),
        ({"unseen_val_videos_per_task": 1}, "data.unseen_val_videos_per_task"),
        ({"split_seed": 0.5}, "data.split_seed"),
        ({"split_seed": -1}, "data.split_seed"),
    ],
)
def test_impossible_values_fail_before_any_work(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        ReacherDataModule(data_dir=str(tmp_path), **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_setup_splits_and_names(data_dir):
    dm = tiny(data_dir, train_sampling="snippets")
    assert dm.test_set_names == ["same_task", "unseen_task"]
    assert dm.n_way == 2 and dm.n_train_classes == len(dm.train_classes) >= 3
    assert set(dm.train_classes) <= {0, 1, 2, 3}
    assert len(dm.train_videos) == len(dm.val_videos) == len(dm.heldout_videos) == 6
    for videos in (dm.train_videos, dm.val_videos, dm.heldout_videos):
        assert np.bincount([v.task_id for v in videos]).tolist() == [2, 2, 2]
    ids = [{id(v) for v in videos} for videos in (dm.train_videos, dm.val_videos, dm.heldout_videos)]
    assert not (ids[0] & ids[1] or ids[0] & ids[2] or ids[1] & ids[2])
    assert dm.val_dataloader().dataset.sequences == dm.val_videos
    # the same split under the same seed, another under another seed
    again = tiny(data_dir)
    assert [v.starts.tolist() for v in again.heldout_videos] == [v.starts.tolist() for v in dm.heldout_videos]
    other = tiny(data_dir, seed=1)
    assert [len(v) for v in other.heldout_videos] != [len(v) for v in dm.heldout_videos]
    # data.split_seed keeps seed 0's split (held-out and validation videos) under seed 1
    kept = tiny(data_dir, seed=1, split_seed=0)
    for name in ("heldout_videos", "val_videos", "train_videos"):
        assert [v.starts.tolist() for v in getattr(kept, name)] == [v.starts.tolist() for v in getattr(dm, name)]
    assert kept.split_signature() == dm.split_signature() != other.split_signature()


def test_prepare_data_reuses_the_dataset(data_dir):
    tiny(data_dir)
    files = {p: p.stat().st_mtime_ns for p in Path(data_dir).glob("*.h5")}
    tiny(data_dir)
    assert {p: p.stat().st_mtime_ns for p in Path(data_dir).glob("*.h5")} == files


def test_episode_batches(data_dir):
    dm = tiny(data_dir, meta_batch_size=3, episodes_per_epoch=6)
    batch = next(iter(dm.train_dataloader()))
    b, ns = batch["support_mask"].shape
    assert b == 3 and batch["support_x"].shape == (3, ns, 3, 16, 64, 64)
    # frames stay uint8 until the network scales them
    assert batch["support_x"].dtype == torch.uint8 and int(batch["support_x"].max()) > 128
    assert batch["n_way"] == 2 and batch["repeat"].tolist() == [0, 0, 0]
    for side in ("support", "query"):
        real = batch[f"{side}_y"][batch[f"{side}_mask"]]
        assert set(real.tolist()) == {0, 1}  # both subtasks of every 2-step video
        assert (batch[f"{side}_x"][~batch[f"{side}_mask"]] == 0).all()
    again = next(iter(tiny(data_dir, meta_batch_size=3, episodes_per_epoch=6, num_workers=1).train_dataloader()))
    assert torch.equal(again["query_x"], batch["query_x"]) and torch.equal(again["support_y"], batch["support_y"])


def test_snippet_batches_have_global_labels(data_dir):
    dm = tiny(data_dir, train_sampling="snippets", snippet_batch_size=8)
    loader = dm.train_dataloader()
    batch = next(iter(loader))
    assert batch["x"].shape == (8, 3, 16, 64, 64) and batch["x"].dtype == torch.uint8
    assert batch["y"].min() >= 0 and batch["y"].max() < dm.n_train_classes
    total = sum(len(v) for v in dm.train_videos)
    assert len(loader) == total // 8
    # a snippet's class is its colour id's position in train_classes
    dataset = loader.dataset
    video = dm.train_videos[0]
    assert dm.train_classes[dataset[0][1]] == int(video.labels[0])


def test_evaluation_loaders_follow_the_protocol(data_dir):
    dm = tiny(data_dir, val_repeats=1, val_max_pairs_per_task=1, eval_repeats=3, max_pairs_per_task=100)
    assert len(dm.val_dataloader().dataset) == 3  # 3 tasks x 1 pair
    dm.setup("test")
    same_task, unseen = dm.test_dataloader()
    # per repeat: all ordered pairs, 3 tasks x 2 (2 held-out videos) and 3 tasks x 6 (3 videos)
    assert [p.repeat for p in same_task.dataset.pairs] == [0] * 6 + [1] * 6 + [2] * 6
    assert len(unseen.dataset.pairs) == 3 * 3 * 6
    assert all(unseen.dataset.sequences[p.demo].task_id == p.task_id for p in unseen.dataset.pairs)
    # the unseen split's colours, never the training ones
    classes = {c for p in unseen.dataset.pairs for c in p.class_order}
    assert classes <= {4, 5, 6, 7}
    first = next(iter(unseen))
    assert first["support_x"].shape[2:] == (3, 16, 64, 64) and first["repeat"].tolist() == [0] * 4


def test_unseen_validation_set_over_unused_colours(data_dir, tmp_path):
    dm = tiny(data_dir, unseen_val_colors=[8, 9, 10, 11], unseen_val_videos_per_task=2)
    plain = tiny(data_dir)
    # its own file beside the preset's; the preset's splits are untouched
    assert dm.val_set_names == ["val", "val_unseen"] and plain.val_set_names == ["val"]
    assert [v.starts.tolist() for v in dm.val_videos] == [v.starts.tolist() for v in plain.val_videos]
    unseen = dm._load("val_unseen")
    assert len(unseen) == 3 * 2  # n_tasks pairs, 2 videos each
    assert {c for goals in dm._tasks["val_unseen"].values() for c in goals} <= {8, 9, 10, 11}
    assert {c for shown in dm._shown_colors["val_unseen"] for c in shown} <= {8, 9, 10, 11}
    loaders = dm.val_dataloader()
    assert len(loaders) == 2 and loaders[1].dataset.sequences == unseen
    assert loaders[0].dataset.sequences == dm.val_videos

    # a real Trainer logs each set under its own prefix
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": None})
    trainer = L.Trainer(accelerator="cpu", limit_val_batches=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, inference_mode=False, default_root_dir=tmp_path)
    trainer.validate(model, datamodule=dm)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    for key in ("val/miou", "val_unseen/miou", "val_unseen/acc", "val_unseen/miou_smoothed"):
        assert 0.0 <= metrics[key] <= 1.0, key
    assert not any("dataloader_idx" in key for key in metrics)


def test_channel_permuted_classifier_learns_the_colours_its_training_colours_become(data_dir):
    from lfo.envs.colors import color_rgb

    dm = tiny(data_dir, train_sampling="snippets", channel_permute=True)
    plain = tiny(data_dir, train_sampling="snippets")
    colours, labels = dm.permuted_colors, dm.permuted_labels
    assert plain.permuted_labels is None and plain.n_train_classes == len(plain.train_classes)
    assert dm.n_train_classes == len(colours) > len(dm.train_classes)
    assert labels.shape == (len(dm.train_classes), 6)
    for c, colour_id in enumerate(dm.train_classes):
        rgb = color_rgb(colour_id)
        assert colours[labels[c, 0]] == pytest.approx(rgb)  # the identity order keeps the colour
        assert colours[labels[c, 1]] == pytest.approx((rgb[0], rgb[2], rgb[1]))
    # the identity order keeps the training colours apart
    assert len(set(labels[:, 0].tolist())) == len(dm.train_classes)
    batch = next(iter(dm.train_dataloader()))
    assert int(batch["y"].max()) < dm.n_train_classes
    # what the loader gives: the plain item with its channels in some order, labelled by the colour it then shows
    permuted, unpermuted = dm.train_dataloader().dataset, plain.train_dataloader().dataset
    orders_seen = set()
    for i in range(0, len(permuted), max(1, len(permuted) // 40)):
        (item, label), (plain_item, plain_label) = permuted[i], unpermuted[i]
        matches = [o for o, order in enumerate(CHANNEL_ORDERS) if torch.equal(item, plain_item[list(order)])]
        assert matches, i
        assert label in {int(labels[plain_label, o]) for o in matches}, i
        orders_seen.update(matches)
    assert len(orders_seen) >= 2


def test_table1_data_config_keeps_plain_hyperparameters(tmp_path):
    """Hydra hands the colour list over as a ListConfig; checkpoints load with weights_only=True."""
    import io

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=table1_a", f"paths.data_dir={tmp_path}",
                                                      f"paths.output_dir={tmp_path}"])
    datamodule = hydra.utils.instantiate(cfg.data)
    assert datamodule.hparams.unseen_val_colors == [8, 9, 10, 11] and type(datamodule.hparams.unseen_val_colors) is list
    assert datamodule.val_set_names == ["val", "val_unseen"]
    buffer = io.BytesIO()
    torch.save(dict(datamodule.hparams), buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["unseen_val_colors"] == [8, 9, 10, 11]
    assert list(tmp_path.iterdir()) == []  # nothing generated before prepare_data


def test_configs_compose_and_instantiate(tmp_path):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["model=classifier", "data=reacher", f"paths.data_dir={tmp_path}", "paths.output_dir=" + str(tmp_path)],
        )
    assert cfg.data.train_sampling == "snippets" and cfg.data.preset == "a"
    datamodule = hydra.utils.instantiate(cfg.data)
    model = hydra.utils.instantiate(cfg.model)
    assert isinstance(datamodule, ReacherDataModule) and isinstance(model, ClassifierLocalizer)
    assert model.hparams.net == {"name": "cnn3d", "norm": "batch", "channels": [8, 16, 16], "n_way": None}
    assert type(model.hparams.net["channels"]) is list and model.hparams.lr == 1e-4
    assert list(tmp_path.iterdir()) == []  # nothing generated before prepare_data


def test_classifier_end_to_end_on_reacher_videos(data_dir, tmp_path):
    L.seed_everything(0)
    dm = ReacherDataModule(
        data_dir=data_dir, train_sampling="snippets", snippet_batch_size=8, eval_repeats=2, max_pairs_per_task=2, **TINY
    )
    model = ClassifierLocalizer({"name": "cnn3d", "n_way": None})
    trainer = L.Trainer(
        accelerator="cpu", max_steps=3, limit_val_batches=1, num_sanity_val_steps=0, limit_train_batches=3,
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        inference_mode=False, default_root_dir=tmp_path,
    )
    trainer.fit(model, datamodule=dm)
    assert model.net.head.out_features == dm.n_train_classes
    # the bench scripts rebuild the datamodule a checkpoint was trained with
    trainer.save_checkpoint(tmp_path / "classifier.ckpt")
    checkpoint = torch.load(tmp_path / "classifier.ckpt", map_location="cpu", weights_only=True)
    rebuilt = ReacherDataModule.from_checkpoint(checkpoint, val_videos_per_task=1)
    assert rebuilt.hparams.data_dir == data_dir and rebuilt.hparams.val_videos_per_task == 1
    assert {k: v for k, v in rebuilt.hparams.items() if k != "val_videos_per_task"} == \
        {k: v for k, v in dm.hparams.items() if k != "val_videos_per_task"}
    with pytest.raises(ValueError, match="datamodule_hyper_parameters"):
        ReacherDataModule.from_checkpoint({"state_dict": {}})
    assert 0.0 <= float(trainer.callback_metrics["val/miou"]) <= 1.0
    metrics = trainer.test(model, datamodule=dm)
    flat = {k: v for result in metrics for k, v in result.items()}
    for key in ("test/miou_same_task", "test/miou_unseen_task", "test/acc_same_task", "test/acc_unseen_task",
                "test/miou_same_task_std", "test/f1@50_unseen_task", "test/map@50_same_task"):
        assert key in flat and np.isfinite(flat[key])
