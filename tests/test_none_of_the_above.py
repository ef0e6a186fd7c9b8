""""None of the above" on episodes whose target reaches a goal the demo never does, and the
choices made on validation episodes (none threshold, Viterbi switch penalty).

- `unseen_goal_pairs` on hand-made tasks, then on a tiny real preset B (4 colours, 4 triples,
  real pybullet videos in the pytest cache): -1 exactly on the unseen goal's snippets.
- The module's test metrics on hand-made probabilities (its `localize` returns the episode's
  `query_x`), with a real Trainer: precision/recall checkable by hand, and the threshold and the
  penalty follow the validation episodes, not the test ones.
- A tiny `train.py model=maml_cnn3d data=reacher data.preset=b` run writes the metrics and the
  sweep file.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from torch.utils.data import DataLoader

from lfo.data.episodes import EvaluationDataset, ItemSequence, collate_episodes
from lfo.data.reacher_datamodule import NONE_TEST_SET, ReacherDataModule, unseen_goal_pairs
from lfo.decoding import best_none_threshold, best_switch_penalty, none_threshold_sweep
from lfo.models.meta_localizer_module import MetaLocalizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# preset B's structure (3 goals of 4 shown: 1 distractor) on 4 colours: all 4 triples are tasks,
# so every demo's distractor is the extra goal of the 3 other tasks. 6 videos per task: 2 held
# out, 2 validation, 2 training; 2 per task in test_unseen. ~10 s to generate once.
TINY_B = {
    "preset": "b", "videos_per_task": 6, "val_videos_per_task": 2,
    "dataset_overrides": {"colors": [0, 1, 2, 3], "unseen_colors": [4, 5, 6, 7], "unseen_videos_per_task": 2},
}


@pytest.fixture(scope="module")
def data_dir(request, tmp_path_factory):
    cache = getattr(request.config, "cache", None)
    return str(cache.mkdir("lfo_reacher_tiny_b") if cache is not None else tmp_path_factory.mktemp("lfo_reacher_tiny_b"))


# ----------------------------------------------------------------------------------------------
# pairs


def test_unseen_goal_pairs_pick_tasks_that_swap_one_goal_for_a_shown_distractor():
    task_classes = {0: (0, 1, 2), 1: (0, 1, 3), 2: (0, 2, 4), 3: (3, 4, 5)}
    # video: task, shown colours (goals + one distractor)
    videos = [(0, (0, 1, 2, 3)), (0, (0, 1, 2, 5)), (1, (0, 1, 3, 2)), (2, (0, 2, 4, 1)), (3, (3, 4, 5, 0))]
    tasks, shown = [t for t, _ in videos], [s for _, s in videos]
    pairs = unseen_goal_pairs(tasks, shown, task_classes, repeats=2, max_pairs_per_task=10, seed=0)
    # video 0 shows 3 unreached: task 1 = {0,1,3}; video 1 shows 5: no task {.,.,5} shares 2 goals;
    # video 2 (task 1) shows 2: task 0 (videos 0, 1); video 3 (task 2, shows 1): task 0; task 3: none
    assert sorted({(p.demo, p.target) for p in pairs}) == [(0, 2), (2, 0), (2, 1), (3, 0), (3, 1)]
    assert len(pairs) == 10 and {p.repeat for p in pairs} == {0, 1}
    for p in pairs:
        assert p.task_id == tasks[p.demo] and sorted(p.class_order) == list(task_classes[p.task_id])
    capped = unseen_goal_pairs(tasks, shown, task_classes, repeats=1, max_pairs_per_task=1, seed=0)
    assert len(capped) == 3  # one per demo task that has a partner


def test_target_snippets_of_the_unseen_goal_and_only_those_are_none():
    task_classes = {0: (0, 1, 2), 1: (0, 1, 3)}
    demo = ItemSequence(torch.zeros(6, 2), np.array([2, 2, 0, 0, 1, 1]), 0)
    target = ItemSequence(torch.zeros(7, 2), np.array([3, 3, 3, 1, 1, 0, 0]), 1)
    pairs = unseen_goal_pairs([0, 1], [(0, 1, 2, 3), (0, 1, 3, 2)], task_classes, 1, 10, seed=0)
    episodes = EvaluationDataset([demo, target], pairs)
    for i, pair in enumerate(pairs):
        episode = episodes[i]
        target_labels = [demo, target][pair.target].labels
        unseen = ~np.isin(target_labels, task_classes[pair.task_id])
        np.testing.assert_array_equal(episode["query_y"].numpy() == -1, unseen)
        assert (episode["support_y"] >= 0).all()  # the demo shows all its goals


def test_tiny_preset_b_has_a_none_test_set_with_the_distractor_labelled_none(data_dir):
    dm = ReacherDataModule(data_dir=data_dir, **TINY_B)
    dm.prepare_data()
    dm.setup("test")
    assert dm.test_set_names == ["same_task", "unseen_task", NONE_TEST_SET]
    loaders = dm.test_dataloader()
    dataset = loaders[-1].dataset
    assert len(dataset) > 0
    shown = dict(zip(map(id, dm._videos["train"]), dm._shown_colors["train"]))
    for i in range(0, len(dataset), 7):
        pair, episode = dataset.pairs[i], dataset[i]
        demo, target = dm.heldout_videos[pair.demo], dm.heldout_videos[pair.target]
        goals = dm.train_task_classes[pair.task_id]
        (unseen,) = set(dm.train_task_classes[target.task_id]) - set(goals)
        assert unseen in shown[id(demo)]  # the demo shows it (its distractor) and never reaches it
        np.testing.assert_array_equal(episode["query_y"].numpy() == -1, target.labels == unseen)
        assert (episode["query_y"] == -1).any() and (episode["support_y"] >= 0).all()
    val = dm.none_val_dataloader().dataset
    assert len(val) > 0 and {id(v) for v in val.sequences} == {id(v) for v in dm.val_videos}

    # the other test sets are exactly what they are without the none set
    off = ReacherDataModule(data_dir=data_dir, none_test=False, **TINY_B)
    off.setup("test")
    assert off.test_set_names == ["same_task", "unseen_task"] and off.none_val_dataloader() is None
    for with_none, without in zip(loaders, off.test_dataloader()):
        assert with_none.dataset.pairs == without.dataset.pairs
    with pytest.raises(ValueError, match="data.none_test"):
        ReacherDataModule(data_dir=data_dir, none_test="yes", **TINY_B)


# ----------------------------------------------------------------------------------------------
# metrics on hand-made probabilities


def _episode(max_probs, target):
    """An n_way 2 episode whose query_x IS the target's class probabilities: class 0 or 1 (the
    target's own class where it has one) gets `max_probs`, the other the rest."""
    target = torch.tensor(target)
    winner = target.clamp_min(0)
    probs = torch.zeros(len(target), 2)
    probs[torch.arange(len(target)), winner] = torch.tensor(max_probs)
    probs[torch.arange(len(target)), 1 - winner] = 1 - torch.tensor(max_probs)
    return {"support_x": torch.zeros(2, 2), "support_y": torch.tensor([0, 1]), "query_x": probs, "query_y": target,
            "n_way": 2, "task_id": 0, "repeat": 0}


# test "none" episode: at 0.6 no snippet is none; at 0.8 snippets 1-3 are: tp 2, fp 1, fn 0
TEST_NONE = [_episode([0.9, 0.7, 0.65, 0.75, 0.95], [0, 0, -1, -1, 1])]
# validation "none" episodes for which 0.6 is best (F1 1 vs 0.5), and for which 0.8 is (F1 0 vs 1)
VAL_NONE_FAVOURS_60 = [_episode([0.55, 0.7, 0.75], [-1, 0, 0])]
VAL_NONE_FAVOURS_80 = [_episode([0.7, 0.75, 0.9], [-1, -1, 0])]
# validation episodes: an isolated flip that Viterbi (penalty 4) removes / a real 1-snippet segment
FLIP = [_episode([0.8] * 5 + [0.4] + [0.8] * 4, [0] * 10)]
SHORT_SEGMENT = [_episode([0.8] * 5 + [0.6] + [0.8] * 4, [0] * 5 + [1] + [0] * 4)]
# the test episodes: two flips and a short segment, so that smoothing (flips 1.0, the segment 0.45)
# and no smoothing (0.45, 1.0) give different means
TEST_SAME = FLIP * 2 + SHORT_SEGMENT
SMOOTHED, UNSMOOTHED = (1.0 + 1.0 + 0.45) / 3, (0.45 + 0.45 + 1.0) / 3


class HandMadeEpisodes(L.LightningDataModule):
    test_set_names = ["same_task", "none_set"]
    n_way = 2

    def __init__(self, val, none_val, test_none):
        super().__init__()
        self.val, self.none_val, self.test_none = val, none_val, test_none

    def _loader(self, episodes):
        return DataLoader(episodes, batch_size=2, collate_fn=collate_episodes)

    def val_dataloader(self):
        return self._loader(self.val)

    def none_val_dataloader(self):
        return self._loader(self.none_val)

    def test_dataloader(self):
        return [self._loader(TEST_SAME), self._loader(self.test_none)]


def _test(tmp_path, data, **model_kwargs):
    model = MetaLocalizer(
        net={"name": "gru", "input_dim": 2, "n_way": 2, "fc_dim": 4, "hidden_dim": 4},
        none_threshold_grid=[0.6, 0.8], switch_penalty_grid=[0.0, 4.0], **model_kwargs,
    )
    model.localize = lambda support_x, support_y, query_x, **_: query_x  # the episode carries its probabilities
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
                        inference_mode=False, default_root_dir=tmp_path)
    trainer.test(model, datamodule=data, verbose=False)
    return model, {k: float(v) for k, v in trainer.callback_metrics.items()}


def test_sweep_and_choices_by_hand():
    pairs = [(e["query_x"].numpy(), e["query_y"].numpy()) for e in TEST_NONE]
    at_60, at_80 = none_threshold_sweep(pairs, [0.6, 0.8])
    assert math.isnan(at_60["none_precision"]) and at_60["none_recall"] == 0.0 and at_60["none_f1"] == 0.0
    assert at_80["none_precision"] == pytest.approx(2 / 3) and at_80["none_recall"] == 1.0
    assert at_80["none_f1"] == pytest.approx(0.8)
    assert best_none_threshold([at_60, at_80]) == 0.8
    flip = [(e["query_x"].numpy(), e["query_y"].numpy()) for e in FLIP]
    penalty, rows = best_switch_penalty(flip, [0.0, 4.0])
    assert penalty == 4.0 and rows[0]["miou_smoothed"] == pytest.approx(0.45) and rows[1]["miou_smoothed"] == 1.0


def test_the_none_threshold_is_chosen_on_validation_and_scored_on_test(tmp_path):
    model, metrics = _test(tmp_path, HandMadeEpisodes(FLIP, VAL_NONE_FAVOURS_60, TEST_NONE), none_threshold="auto")
    assert metrics["test/none_threshold"] == pytest.approx(0.6)
    assert metrics["test/none_recall_none_set"] == 0.0 and math.isnan(metrics["test/none_precision_none_set"])
    # the sweep on the test set is reported, whatever was chosen
    assert metrics["test/none_precision@80_none_set"] == pytest.approx(2 / 3)
    assert metrics["test/none_recall@80_none_set"] == 1.0 and metrics["test/none_f1@80_none_set"] == pytest.approx(0.8)
    assert "test/none_f1@80_same_task" not in metrics  # no -1 ground truth there: no sweep
    assert [r["threshold"] for r in model.none_sweeps["validation"]] == [0.6, 0.8]

    _, metrics = _test(tmp_path, HandMadeEpisodes(FLIP, VAL_NONE_FAVOURS_80, TEST_NONE), none_threshold="auto")
    assert metrics["test/none_threshold"] == pytest.approx(0.8)  # other validation episodes, the same test ones
    assert metrics["test/none_precision_none_set"] == pytest.approx(2 / 3) and metrics["test/none_recall_none_set"] == 1.0


def test_the_switch_penalty_follows_the_validation_episodes_unless_set(tmp_path):
    _, smoothing_helps = _test(tmp_path, HandMadeEpisodes(FLIP, [], TEST_NONE))
    _, smoothing_hurts = _test(tmp_path, HandMadeEpisodes(SHORT_SEGMENT, [], TEST_NONE))
    assert smoothing_helps["test/viterbi_penalty"] == 4.0 and smoothing_hurts["test/viterbi_penalty"] == 0.0
    # the same test episodes, scored with each choice
    assert smoothing_helps["test/miou_smoothed_same_task"] == pytest.approx(SMOOTHED)
    assert smoothing_hurts["test/miou_smoothed_same_task"] == pytest.approx(UNSMOOTHED)
    assert smoothing_hurts["test/miou_same_task"] == pytest.approx(UNSMOOTHED)
    _, fixed = _test(tmp_path, HandMadeEpisodes(SHORT_SEGMENT, [], TEST_NONE), switch_penalty=4.0)
    assert fixed["test/viterbi_penalty"] == 4.0
    assert fixed["test/miou_smoothed_same_task"] == pytest.approx(SMOOTHED)  # set, not chosen
    assert "test/none_threshold" not in fixed  # none_threshold null: off


def test_the_decoding_is_chosen_on_validation_when_auto(tmp_path):
    grid = {"decoding": "auto", "decoding_grid": ["argmax", "median"]}
    model, filtering_helps = _test(tmp_path, HandMadeEpisodes(FLIP, [], TEST_NONE), **grid)
    assert model.chosen_decoding == "median" and model.decoding == "median"
    assert filtering_helps["test/val_miou_smoothed_median"] == 1.0
    assert filtering_helps["test/val_miou_smoothed_argmax"] == pytest.approx(0.45)
    # the same test episodes, decoded with the choice
    assert filtering_helps["test/miou_smoothed_same_task"] == pytest.approx(SMOOTHED)
    assert "test/viterbi_penalty" not in filtering_helps  # Viterbi is not in use
    model, filtering_hurts = _test(tmp_path, HandMadeEpisodes(SHORT_SEGMENT, [], TEST_NONE), **grid)
    assert model.chosen_decoding == "argmax"
    assert filtering_hurts["test/miou_smoothed_same_task"] == pytest.approx(UNSMOOTHED)
    assert filtering_hurts["test/decoding_chosen_argmax"] == 1.0 and "test/decoding_chosen_median" not in filtering_hurts
    # with Viterbi among the candidates, its penalty is chosen first and it is scored with it
    model, scored = _test(tmp_path, HandMadeEpisodes(FLIP, [], TEST_NONE), decoding="auto", decoding_grid=["viterbi", "median"])
    assert model.chosen_switch_penalty == 4.0
    assert [row["miou_smoothed"] for row in model.decoding_scores] == [1.0, 1.0] and model.chosen_decoding == "viterbi"
    assert scored["test/miou_smoothed_same_task"] == pytest.approx(SMOOTHED)
    # a penalty of 0 keeps the flips: Viterbi scored with the chosen penalty, not a fixed one
    model, scored = _test(tmp_path, HandMadeEpisodes(SHORT_SEGMENT, [], TEST_NONE), decoding="auto",
                          decoding_grid=["viterbi", "median"])
    assert model.chosen_switch_penalty == 0.0 and model.chosen_decoding == "viterbi"
    assert scored["test/miou_smoothed_same_task"] == pytest.approx(UNSMOOTHED)


def test_auto_decoding_before_its_choice_and_without_validation_episodes():
    net = {"name": "gru", "input_dim": 2, "n_way": 2}
    assert MetaLocalizer(net=net, decoding="auto").decoding == "viterbi"  # during fit: Viterbi, when in the grid
    assert MetaLocalizer(net=net, decoding="auto", decoding_grid=["median", "segments"]).decoding == "median"
    model = MetaLocalizer(net=net, decoding="auto")
    model.localize = lambda support_x, support_y, query_x, **_: query_x
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
                        inference_mode=False)
    with pytest.raises(ValueError, match="model.decoding=auto chooses the decoding on validation episodes"):
        trainer.test(model, datamodule=HandMadeEpisodes([], [], TEST_NONE), verbose=False)


def test_auto_threshold_without_validation_none_episodes_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="none_val_dataloader"):
        _test(tmp_path, HandMadeEpisodes(FLIP, [], TEST_NONE), none_threshold="auto")


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"none_threshold": "sometimes"}, "model.none_threshold"),
        ({"switch_penalty": -1.0}, "model.switch_penalty"),
        ({"none_threshold_grid": [0.5, 1.5]}, "model.none_threshold_grid"),
        ({"none_threshold_grid": [0.5, 0.501]}, "model.none_threshold_grid"),
        ({"switch_penalty_grid": []}, "model.switch_penalty_grid"),
        ({"decoding": "best"}, "model.decoding"),
        ({"decoding_grid": ["viterbi", "mode"]}, "model.decoding_grid"),
        ({"decoding_grid": ["median", "median"]}, "model.decoding_grid"),
    ],
)
def test_bad_choices_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        MetaLocalizer(net={"name": "gru", "input_dim": 2, "n_way": 2}, **bad)


# ----------------------------------------------------------------------------------------------
# end to end


def test_train_py_on_tiny_preset_b_writes_the_none_metrics_and_the_sweep(data_dir, tmp_path):
    from lfo.training import train

    overrides = [
        "model=maml_cnn3d", "data=reacher", "data.preset=b", "data.videos_per_task=6", "data.val_videos_per_task=2",
        "+data.dataset_overrides.colors=[0,1,2,3]", "+data.dataset_overrides.unseen_colors=[4,5,6,7]",
        "+data.dataset_overrides.unseen_videos_per_task=2", f"paths.data_dir={data_dir}",
        "model.none_threshold=auto", "model.inner_steps=1", "model.first_order=true",
        "data.meta_batch_size=1", "data.eval_batch_size=2", "data.eval_repeats=1", "data.none_max_pairs_per_task=2",
        "data.max_pairs_per_task=2", "data.val_max_pairs_per_task=2",
        "trainer.accelerator=cpu", "trainer.max_steps=1", "trainer.val_check_interval=1", "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=1", "logger=none", "callbacks.progress_bar=null", "+print_config=false",
        f"paths.output_dir={tmp_path}",
    ]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides)
    metrics = train(cfg)
    assert cfg.data.none_test is None and cfg.model.switch_penalty == "auto"
    for key in ("test/miou_same_task", "test/miou_unseen_task", f"test/miou_{NONE_TEST_SET}"):
        assert 0.0 <= metrics[key] <= 1.0, key
    assert any(metrics["test/none_threshold"] == pytest.approx(t) for t in cfg.model.none_threshold_grid)
    assert metrics["test/viterbi_penalty"] in cfg.model.switch_penalty_grid
    assert 0.0 <= metrics[f"test/none_recall_{NONE_TEST_SET}"] <= 1.0
    assert 0.0 <= metrics[f"test/none_recall@99_{NONE_TEST_SET}"] <= 1.0
    with open(tmp_path / "results" / "none_threshold_sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["episodes"] for r in rows} == {"validation", NONE_TEST_SET}
    assert sum(r["chosen"] == "True" for r in rows) == 2  # the chosen threshold, in both
    assert (tmp_path / "results" / "viterbi_penalty.csv").is_file()


def test_threshold_choice_is_by_miou_not_by_none_f1_alone():
    # the measured case (docs/results.md): an unsure localizer gets its best "none" F1 by calling
    # every snippet "none" (0.9), which costs the real segments; mIoU picks the threshold between
    rows = [{"threshold": 0.6, "miou": 0.236, "none_f1": 0.485}, {"threshold": 0.7, "miou": 0.280, "none_f1": 0.627},
            {"threshold": 0.9, "miou": 0.253, "none_f1": 0.672}]
    assert best_none_threshold(rows) == 0.7
    tie = [{"threshold": 0.8, "miou": 0.3, "none_f1": 0.5}, {"threshold": 0.6, "miou": 0.3, "none_f1": 0.4}]
    assert best_none_threshold(tie) == 0.8
