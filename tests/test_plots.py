"""Barcode and cumulative-reward figures, PNG saving, and the segmentation-plot callback in a real Trainer."""

import os
from pathlib import Path

import cv2
import lightning as L
import matplotlib
import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb

from lfo import plots
from lfo.callbacks.segmentation_plots import SegmentationPlots
from lfo.data.episodes import EvaluationDataset, ItemSequence, collate_episodes, evaluation_pairs


def _strip_values(ax) -> np.ndarray:
    return np.asarray(ax.images[0].get_array())[0]


def _strip_colors(ax) -> np.ndarray:
    image = ax.images[0]
    return image.cmap(image.norm(np.asarray(image.get_array())[0]))[:, :3]


def test_barcode_rows_show_demo_truth_and_prediction_in_label_colours():
    orange, green = (1.0, 0.5, 0.0), (0.0, 0.8, 0.0)
    demo = [0, 0, 0, 1, 1]
    truth = [0, 0, 0, 0, 1, 1, 1, 1]
    pred = [0, 0, 1, -1, 1, 1, 1, 1]
    fig = plots.barcode_figure(demo, truth, pred, label_colors=[orange, green], label_names=["orange", "green"])
    demo_ax, truth_ax, pred_ax = fig.axes
    assert [ax.get_ylabel().split(" (")[0] for ax in fig.axes] == ["demo", "target: ground truth", "target: prediction"]
    assert "acc 0.75" in pred_ax.get_ylabel()
    expected = {0: orange, 1: green, -1: plots.NONE_COLOR}
    for ax, labels in ((demo_ax, demo), (truth_ax, truth), (pred_ax, pred)):
        np.testing.assert_allclose(_strip_colors(ax), [expected[v] for v in labels], atol=1e-6)
    # the two target strips share the time axis; the demo keeps its own length
    assert truth_ax.get_xlim() == pred_ax.get_xlim() == (0.0, 8.0)
    assert demo_ax.get_xlim() == (0.0, 5.0)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend == ["none", "orange", "green"]


def test_barcode_without_ground_truth_and_with_default_colours():
    fig = plots.barcode_figure(torch.tensor([0, 1, 2]), None, torch.tensor([2, 2, 0, 1]))
    assert len(fig.axes) == 2
    np.testing.assert_array_equal(_strip_values(fig.axes[1]), [3, 3, 1, 2])
    # three labels get three different colours
    assert len({tuple(c) for c in _strip_colors(fig.axes[0])}) == 3


@pytest.mark.parametrize(
    "args, kwargs, message",
    [
        (([0, 1], [0, 1, 1], [0, 1]), {}, "target_gt has 3"),
        (([0, -2], [0], [0]), {}, "demo_labels: labels must be >= -1"),
        (([0, 1, 2], [0], [0]), {"label_colors": ["red", "blue"]}, "labels need 3"),
        (([[0, 1]], [0], [0]), {}, "1-d sequence"),
        (([0.5], [0], [0]), {}, "integer labels"),
    ],
)
def test_barcode_rejects_bad_labels(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        plots.barcode_figure(*args, **kwargs)


def test_save_figure_writes_a_png_and_leaves_pyplot_alone(tmp_path):
    import matplotlib.pyplot as plt

    backend = matplotlib.get_backend()
    fig = plots.barcode_figure([0, 1], [0, 1], [1, 1])
    path = plots.save_figure(fig, tmp_path / "sub" / "barcode.png")
    image = cv2.imread(str(path))
    assert image is not None and image.ndim == 3 and image.shape[0] > 50
    assert [p.name for p in path.parent.iterdir()] == ["barcode.png"]
    assert plt.get_fignums() == [] and matplotlib.get_backend() == backend
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it, not owner-only


def test_save_figure_leaves_nothing_behind_on_failure(tmp_path, monkeypatch):
    fig = plots.barcode_figure([0], [0], [0])

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError):
        plots.save_figure(fig, tmp_path / "barcode.png")
    assert list(tmp_path.iterdir()) == []


def test_cumulative_reward_curves_and_subtask_shading():
    reward = np.array([1.0, 2.0, -1.0, 0.5])
    fig = plots.cumulative_reward_figure(
        {"learned": reward, "ground truth": torch.tensor(reward * 2)},
        subtask_labels=[0, 0, 1, 1], subtask_names=["orange", "green"], subtask_colors=["orange", "green"],
    )
    ax = fig.axes[0]
    learned, truth = [line for line in ax.get_lines() if line.get_label() in ("learned", "ground truth")]
    np.testing.assert_allclose(learned.get_ydata(), [1.0, 3.0, 2.0, 2.5])
    np.testing.assert_allclose(truth.get_ydata(), [2.0, 6.0, 4.0, 5.0])
    spans = [p for p in ax.patches]
    assert len(spans) == 2
    np.testing.assert_allclose(spans[0].get_facecolor()[:3], to_rgb("orange"))
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["learned", "ground truth", "orange", "green"]


def test_cumulative_reward_rejects_bad_series():
    with pytest.raises(ValueError, match="at least one"):
        plots.cumulative_reward_figure({})
    with pytest.raises(ValueError, match="'r'.*shape"):
        plots.cumulative_reward_figure({"r": np.zeros((2, 2))})


def _episode_loader(n_episodes=6, batch_size=3, seed=0):
    """Fixed evaluation episodes of random 4-d items, two tasks, padded and masked by the real collation."""
    rng = np.random.default_rng(seed)
    videos = []
    for task, classes in enumerate([(0, 1), (2, 3)]):
        for length in (7, 9, 8):
            labels = np.repeat(classes, [length // 2, length - length // 2])
            videos.append(ItemSequence(torch.as_tensor(rng.normal(size=(length, 4)), dtype=torch.float32), labels, task))
    pairs = evaluation_pairs(videos, repeats=1, max_pairs_per_task=n_episodes // 2, seed=seed)
    return torch.utils.data.DataLoader(EvaluationDataset(videos, pairs), batch_size=batch_size, collate_fn=collate_episodes)


class _LocalizerStandIn(L.LightningModule):
    """The public one-shot interface of the localizers (docs/architecture.md) on a linear net."""

    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(4, 2)
        self.localized = []

    def localize(self, support_x, support_y, query_x, n_way=None):
        assert n_way == 2  # the episode's, passed by the callback
        probs = self.layer(query_x).softmax(-1)
        self.localized.append(probs.detach().clone())  # what each call answered, in order
        return probs

    def label(self, probs):
        return probs.argmax(-1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch["support_x"]).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        pass

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit_with_callback(tmp_path, callback, module=None, loggers=False):
    module = module or _LocalizerStandIn()
    trainer = L.Trainer(
        max_steps=4, val_check_interval=2, check_val_every_n_epoch=None, limit_val_batches=2,
        logger=loggers, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        default_root_dir=tmp_path, callbacks=[callback], num_sanity_val_steps=1,
    )
    trainer.fit(module, _episode_loader(), _episode_loader())
    return module


def test_callback_writes_barcodes_of_the_first_episodes_after_each_validation(tmp_path, monkeypatch):
    drawn = []
    original = plots.barcode_figure

    def recording_barcode(demo, gt, pred, **kwargs):
        drawn.append((np.asarray(demo), np.asarray(gt), np.asarray(pred), kwargs["label_names"]))
        return original(demo, gt, pred, **kwargs)

    monkeypatch.setattr(plots, "barcode_figure", recording_barcode)
    callback = SegmentationPlots(dirpath=str(tmp_path / "plots"), n_episodes=4)
    module = _fit_with_callback(tmp_path, callback)
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    # validations at steps 2 and 4, four episodes each (the first spans two batches); none at the sanity check
    assert names == [f"val_barcode_ep{e}_step{s:06d}.png" for e in range(4) for s in (2, 4)]
    assert cv2.imread(str(tmp_path / "plots" / names[0])) is not None
    assert len(module.localized) == 8
    # padding removed: the strips have each video's own length, the labels match the episodes, and
    # the prediction strip is the module's own labelling of what it localized
    episodes = [e for batch in _episode_loader() for e in _unbatch(batch)][:4]
    for (demo, gt, pred, names), (support_y, query_y), probs in zip(drawn[:4], episodes, module.localized[:4]):
        assert names == ["demo step 0", "demo step 1"]
        np.testing.assert_array_equal(demo, support_y)
        np.testing.assert_array_equal(gt, query_y)
        np.testing.assert_array_equal(pred, probs.argmax(-1).numpy())
    assert any((pred != gt).any() for _, gt, pred, _ in drawn[:4])  # an untrained layer: not the ground truth


def _unbatch(batch):
    for i in range(len(batch["support_y"])):
        yield batch["support_y"][i][batch["support_mask"][i]].numpy(), batch["query_y"][i][batch["query_mask"][i]].numpy()


def test_callback_logs_images_to_wandb_when_attached(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from lightning.pytorch.loggers import WandbLogger

    logger = WandbLogger(project="lfo-test", save_dir=str(tmp_path), offline=True)
    logged = []
    original = logger.log_image

    def recording_log_image(key, images, step=None, **kwargs):
        logged.append((key, list(images), step))
        original(key=key, images=images, step=step, **kwargs)

    monkeypatch.setattr(logger, "log_image", recording_log_image)
    callback = SegmentationPlots(dirpath=str(tmp_path / "plots"), n_episodes=2, every_n_validations=2)
    try:
        _fit_with_callback(tmp_path, callback, loggers=[logger])
    finally:
        logger.experiment.finish()
    # every second validation: the one at step 2 of the two (steps 2, 4)
    assert [(key, step, len(images)) for key, images, step in logged] == [("val/barcodes", 2, 2)]
    media = list((tmp_path / "wandb").rglob("media/images/val/barcodes*.png"))
    assert len(media) == 2


def test_callback_on_a_module_without_localize_warns_and_writes_nothing(tmp_path):
    class NotALocalizer(_LocalizerStandIn):
        localize = None

    with pytest.warns(UserWarning, match="no localize"):
        _fit_with_callback(tmp_path, SegmentationPlots(dirpath=str(tmp_path / "plots")), module=NotALocalizer())
    assert not (tmp_path / "plots").exists()


def test_callback_keeps_its_schedule_in_checkpoints(tmp_path):
    callback = SegmentationPlots(dirpath=str(tmp_path / "first"), n_episodes=1, every_n_validations=2)
    _fit_with_callback(tmp_path, callback)
    assert callback.state_dict() == {"validations_seen": 2}
    # a run resumed after one validation: its next ones are the 2nd (skipped) and the 3rd (plotted)
    resumed = SegmentationPlots(dirpath=str(tmp_path / "resumed"), n_episodes=1, every_n_validations=2)
    resumed.load_state_dict({"validations_seen": 1})
    _fit_with_callback(tmp_path, resumed)
    assert [p.name for p in (tmp_path / "resumed").iterdir()] == ["val_barcode_ep0_step000004.png"]


def test_callback_config_composes_with_the_default_callbacks(tmp_path):
    import hydra
    from hydra import compose, initialize_config_dir

    configs = Path(__file__).resolve().parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
        cfg = compose("train", overrides=["callbacks=[default,segmentation_plots]", f"paths.output_dir={tmp_path}"])
    assert {"model_checkpoint", "segmentation_plots"} <= set(cfg.callbacks)
    callback = hydra.utils.instantiate(cfg.callbacks.segmentation_plots)
    assert isinstance(callback, SegmentationPlots) and callback.dirpath == tmp_path / "plots"


def test_log_images_skips_loggers_without_images(tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    path = plots.save_figure(plots.barcode_figure([0], [0], [0]), tmp_path / "b.png")
    assert plots.log_images([CSVLogger(tmp_path)], "val/barcodes", [path]) == 0


def test_success_curves_smooth_the_training_rate_and_join_the_evaluations():
    rows = [{"steps": 100, "train_success_rate": 0.0}, {"steps": 200, "train_success_rate": 1.0},
            {"steps": 300, "train_success_rate": 1.0, "eval_success_rate": 0.5},
            {"steps": 400, "train_success_rate": 0.0, "eval_success_rate": None},
            {"steps": 500, "train_success_rate": 1.0, "eval_success_rate": 0.9}]
    fig = plots.success_curve_figure({"subtask 0": rows, "subtask 1": rows[:2]}, smooth=2, title="t")
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    assert set(lines) == {"subtask 0 (training)", "subtask 0 (evaluation)", "subtask 1 (training)"}
    # a running mean over 2 rollouts; the first row is its own mean
    np.testing.assert_allclose(lines["subtask 0 (training)"].get_ydata(), [0.0, 0.5, 1.0, 0.5, 0.5])
    np.testing.assert_allclose(lines["subtask 0 (evaluation)"].get_xdata(), [300, 500])
    np.testing.assert_allclose(lines["subtask 0 (evaluation)"].get_ydata(), [0.5, 0.9])
    assert lines["subtask 0 (training)"].get_color() != lines["subtask 1 (training)"].get_color()


def test_success_curves_reject_no_curves_and_a_bad_window():
    with pytest.raises(ValueError, match="at least one"):
        plots.success_curve_figure({})
    with pytest.raises(ValueError, match="smooth"):
        plots.success_curve_figure({"a": [{"steps": 1, "train_success_rate": 0.0}]}, smooth=0)
