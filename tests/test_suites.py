"""Experiments made of several runs (lfo/suites.py): column configs, resume, the Table II record."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from cli import ROOT, TINY_REACHER, run_script
from lfo import paper
from lfo.errors import LfoInputError
from lfo.suites import (changed_settings, check_suite, column_configs, mean_over_seeds, ppo_steps, table1_extra, table2_body,
                         table2_markdown)



def _columns(overrides, output_dir):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides + [f"paths.output_dir={output_dir}"])
        return cfg, column_configs(cfg, overrides)


def test_table2_columns_compose_with_the_suite_budgets(tmp_path):
    cfg, columns = _columns(["experiment=table2", "suite.ppo_steps=1234", "seed=3"], tmp_path)
    assert list(columns) == ["localizer_classifier", "localizer", "gt_segmentation", "localizer_clips",
                             "single_demo", "unsegmented", "gt_segmentation_bc"]
    for name, (folder, column) in columns.items():
        assert folder == tmp_path / name and column.paths.output_dir == str(folder)
        assert "suite" not in column or column.suite is None
        assert column.seed == 3  # the command line reaches every column
    assert columns["localizer"][1].model.init_from == str(tmp_path / "localizer_classifier/checkpoints/last.ckpt")
    assert columns["localizer"][1].model.first_order is True
    clips = columns["localizer_clips"][1]
    assert clips.data.clip_source == "localizer"
    assert clips.data.localizer_ckpt == str(tmp_path / "localizer/checkpoints/last.ckpt")
    for name in ("gt_segmentation", "localizer_clips", "single_demo", "unsegmented", "gt_segmentation_bc"):
        column = columns[name][1]
        assert column.model._target_.endswith("RewardPairwiseModule")
        assert column.data._target_.endswith("RewardClipDataModule")
        assert column.callbacks.ppo_evaluation.ppo.total_timesteps == 1234
        assert column.callbacks.ppo_evaluation.ppo.normalize_reward is cfg.suite.ppo_normalize_reward
    assert columns["gt_segmentation"][1].callbacks.ppo_evaluation.gt_reward is True
    assert columns["localizer_clips"][1].callbacks.ppo_evaluation.chain_trials == 300
    assert columns["gt_segmentation_bc"][1].callbacks.ppo_evaluation.behavior_cloning is True
    # the single demo leaves no validation pairs to choose g's checkpoint by
    assert columns["single_demo"][1].callbacks.model_checkpoint.monitor is None
    assert columns["gt_segmentation"][1].callbacks.model_checkpoint.monitor == "val/pair_acc"
    # every reward source of the record names a column that exists
    assert set(paper.TABLE2) <= set(cfg.suite.sources)
    assert {spec.column for spec in cfg.suite.sources.values()} <= set(columns)


def test_table2_beyond_adds_the_reward_recipe_to_the_reward_columns_only(tmp_path):
    _, columns = _columns(["experiment=table2_beyond"], tmp_path)
    for name in ("gt_segmentation", "localizer_clips", "single_demo", "unsegmented", "gt_segmentation_bc"):
        column = columns[name][1]
        assert column.model.order_head == "difference" and column.model.ensemble == 3
        assert column.model.reward_form == "progress"
        assert column.data.off_demo_frames == 4000 and column.data.near_pair_fraction == 0.5
    assert "order_head" not in columns["localizer"][1].model
    assert columns["gt_segmentation_bc"][1].callbacks.ppo_evaluation.chain_trials == 300
    assert columns["localizer_clips"][1].data.clip_source == "localizer"  # the column's own still apply
    _, paper_columns = _columns(["experiment=table2"], tmp_path)
    assert paper_columns["gt_segmentation"][1].model.order_head == "concat"
    with pytest.raises(ValueError, match="extra_overrides"):
        _columns(["experiment=table2", "+suite.extra_overrides.nope=[trainer.max_steps]"], tmp_path)


def test_table2_localized_drops_columns_and_sources_set_to_null(tmp_path):
    cfg, columns = _columns(["experiment=table2_localized"], tmp_path)
    assert list(columns) == ["localizer_classifier", "localizer", "localizer_clips", "gt_segmentation_bc"]
    assert columns["localizer"][1].trainer.max_steps == 1100
    for name in ("localizer_clips", "gt_segmentation_bc"):
        column = columns[name][1]
        assert column.model.order_head == "difference" and column.model.ensemble == 3  # table2_beyond's recipe
        ppo = column.callbacks.ppo_evaluation
        assert ppo.behavior_cloning is True and ppo.ppo.bc_epochs == 200 and ppo.chain_trials == 300
        assert ppo.ppo.subtask_start == "previous_target" and ppo.ppo.total_timesteps == 1_000_000
    assert columns["localizer_clips"][1].data.localizer_boundary_trim == 24
    assert columns["gt_segmentation_bc"][1].data.clip_source == "gt"
    body = table2_body(cfg.suite, {"localizer_clips": {"ppo/success_rate_subtask_0": 0.5}}, {})
    assert set(body) == {"localizer", "gt_segmentation_bc", "whole_task"}
    assert body["localizer"]["subtask_0"] == 0.5


def test_table2_classifier_clips_localizes_with_the_classifier_and_counts_every_restart(tmp_path):
    cfg, columns = _columns(["experiment=table2_classifier_clips"], tmp_path)
    assert list(columns) == ["localizer_classifier", "localizer_clips", "gt_segmentation_bc"]
    classifier = columns["localizer_classifier"][1]
    assert classifier.model._target_.endswith("ClassifierLocalizer")
    assert classifier.trainer.max_steps == 10000 and classifier.test is True
    clips = columns["localizer_clips"][1]
    assert clips.data.localizer_ckpt == str(tmp_path / "localizer_classifier/checkpoints/last.ckpt")
    assert clips.data.localizer_boundary_trim == 24 and clips.model.ensemble == 3
    for name in ("localizer_clips", "gt_segmentation_bc"):
        ppo = columns[name][1].callbacks.ppo_evaluation
        assert ppo.ppo.restarts == 2 and ppo.ppo.ent_coef == 0.01 and ppo.ppo.total_timesteps == 300_000
        assert ppo.ppo.subtask_start == "previous_target" and ppo.chain_trials == 300
        assert ppo_steps(columns[name][1]) == 2 * 301_056  # both restarts spend the budget, in whole rollouts
    assert list(cfg.suite.seeds) == [0, 1, 2, 3]
    # the seeds share the classifier, as they share table2_localized's MAML localizer
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        seeded = column_configs(cfg, ["experiment=table2_classifier_clips"], seed=2)
    assert seeded["localizer_classifier"][0] == tmp_path / "localizer_classifier"
    assert seeded["localizer_clips"][0] == tmp_path / "seed_2" / "localizer_clips"


def test_table2_meta_clips_localizes_with_head_only_maml_at_its_best_checkpoint(tmp_path):
    cfg, columns = _columns(["experiment=table2_meta_clips"], tmp_path)
    assert list(columns) == ["localizer_classifier", "localizer", "localizer_clips", "gt_segmentation_bc"]
    classifier, localizer = columns["localizer_classifier"][1], columns["localizer"][1]
    assert classifier.trainer.max_steps == 10000 and classifier.test is False
    assert localizer.model.init_from == str(tmp_path / "localizer_classifier/checkpoints/last.ckpt")
    assert localizer.model.inner_params == "head" and localizer.model.first_order is False
    # 600 iterations, the localizer its Table II results were measured with (table1_a now runs 1 200)
    assert localizer.trainer.max_steps == 600 and localizer.data.preset == "a"
    # the localizer's best checkpoint by validation, which lfo.training keeps as best.ckpt
    assert columns["localizer_clips"][1].data.localizer_ckpt == str(tmp_path / "localizer/checkpoints/best.ckpt")
    for name in ("localizer_clips", "gt_segmentation_bc"):
        ppo = columns[name][1].callbacks.ppo_evaluation
        assert ppo.ppo.restarts == 2 and ppo.ppo.ent_coef == 0.01 and ppo.ppo.total_timesteps == 300_000
        # the losing restart stops at restart_select_at: only its steps until then count
        assert ppo.ppo.restart_select_at == 200_000 and ppo_steps(columns[name][1]) == 301_056 + 200_704
    _, classifier_clips = _columns(["experiment=table2_classifier_clips"], tmp_path)
    assert classifier_clips["localizer_clips"][1].data.localizer_ckpt.endswith("/checkpoints/last.ckpt")


def test_table2_keypoints_gives_every_paper_source_the_same_recipe(tmp_path):
    cfg, columns = _columns(["experiment=table2_keypoints"], tmp_path)
    assert list(columns) == ["localizer_classifier", "localizer", "gt_segmentation", "localizer_clips",
                             "single_demo", "unsegmented"]
    assert {k for k, v in cfg.suite.sources.items() if v is not None} == set(paper.TABLE2)
    assert list(cfg.suite.seeds) == [0, 1, 2, 3]
    assert columns["localizer"][1].model.inner_params == "head"  # table2_meta_clips' localizer
    sources = {"gt_segmentation": "gt", "localizer_clips": "localizer", "single_demo": "single_demo",
               "unsegmented": "unsegmented"}
    for name, clip_source in sources.items():
        column = columns[name][1]
        assert column.data.clip_source == clip_source
        assert column.model.embedder == "keypoints" and column.model.ensemble == 3
        ppo = column.callbacks.ppo_evaluation
        assert ppo.behavior_cloning is True and ppo.ppo.subtask_start == "previous_target"
        assert ppo.ppo.joint_speed_cost == 0.002 and ppo.ppo.ent_coef == 0.01
        assert ppo.ppo.restarts == 2 and ppo_steps(column) == 2 * 301_056  # both restarts to 3e5 (147 rollouts)
    assert columns["gt_segmentation"][1].callbacks.ppo_evaluation.gt_reward is True
    assert columns["single_demo"][1].callbacks.model_checkpoint.monitor is None
    assert columns["localizer_clips"][1].data.localizer_boundary_trim == 24
    assert columns["localizer_clips"][1].callbacks.ppo_evaluation.chain_trials == 300


def test_table2_body_reads_each_source_from_its_column_and_prefix(tmp_path):
    cfg, _ = _columns(["experiment=table2", "suite.ppo_steps=4096"], tmp_path)
    results = {
        "gt_segmentation": {"ppo/success_rate_subtask_0": 0.5, "ppo/success_rate_subtask_1": 0.6,
                            "ppo_gt/success_rate_subtask_0": 0.9, "ppo_gt/success_rate_subtask_1": 1.0},
        "localizer_clips": {"ppo/success_rate_subtask_0": 0.7, "ppo/success_rate_subtask_1": 0.8,
                            "ppo/whole_task_success": 0.55},
        "single_demo": {"ppo/success_rate_subtask_0": 0.1},
    }
    _, columns = _columns(["experiment=table2", "suite.ppo_steps=4096"], tmp_path)
    steps = {name: ppo_steps(column) for name, (_, column) in columns.items()}
    assert steps["localizer"] is None and steps["single_demo"] == 4096
    steps["single_demo"] = 100  # a column run (and read back) with another budget
    body = table2_body(cfg.suite, results, steps)
    assert body["gt_reward"] == {"subtask_0": 0.9, "subtask_1": 1.0, "steps": 4096}
    assert body["gt_segmentation"] == {"subtask_0": 0.5, "subtask_1": 0.6, "steps": 4096}
    assert body["localizer"]["subtask_1"] == 0.8 and body["whole_task"] == 0.55
    assert body["single_demo"] == {"subtask_0": 0.1, "subtask_1": None, "steps": 100}
    assert body["unsegmented"]["subtask_0"] is None
    record = {"command": "python train.py experiment=table2", "seeds": [0], "wall_s": 12.0, "machine": "2-core CPU"}
    markdown = table2_markdown("table2", body, record, {"localizer: test/miou_same_task": 0.4})
    assert "| localizer | 0.7000 | 0.8000 | 0.8533 | 0.6800 | 4096 |" in markdown
    assert "| unsegmented | – | – |" in markdown
    assert "| gt_segmentation_bc | – | – | – | – | 4096 |" in markdown  # beyond the paper: no paper numbers
    assert "**0.5500**" in markdown and "test/miou_same_task: 0.4000" in markdown


def test_a_column_read_back_names_the_settings_it_ran_with_that_differ_from_the_request(tmp_path):
    from lfo import runs

    _, columns = _columns(["experiment=table1_a"], tmp_path / "out")
    folder, column = columns["meta_learning"]
    folder.mkdir(parents=True)
    runs.save_resolved_config(column, folder)  # as train.py saves it
    # another machine's paths, another progress bar, a DataLoader worker: the same run
    _, elsewhere = _columns(["experiment=table1_a", "paths.data_dir=/elsewhere", "callbacks.progress_bar=null",
                             "data.num_workers=1"], tmp_path / "out")
    assert changed_settings(folder, elsewhere["meta_learning"][1]) == []
    # saved before a setting existed whose null default keeps the old behaviour: the same run; named once set
    saved = (folder / "config.yaml").read_text()
    assert "split_seed: null" in saved
    (folder / "config.yaml").write_text(saved.replace("split_seed: null", ""))
    assert changed_settings(folder, elsewhere["meta_learning"][1]) == []
    _, pinned = _columns(["experiment=table1_a", "data.split_seed=3"], tmp_path / "out")
    assert changed_settings(folder, pinned["meta_learning"][1]) == ["data.split_seed: '(absent)' -> 3"]
    _, recolored = _columns(["experiment=table1_a_recolored"], tmp_path / "out")
    changed = changed_settings(folder, recolored["meta_learning"][1])
    assert "data.recolor_targets: 0.0 -> 0.5" in changed and not any(c.startswith("paths.") for c in changed)


def test_a_table_with_unfinished_columns_stays_in_the_output_folder(tmp_path):
    # a suite.only process whose other column is not finished: the results file and doc keep their table
    out = tmp_path / "demo"
    (out / "classifier").mkdir(parents=True)
    (out / "classifier" / "metrics.json").write_text(json.dumps({"test/miou_same_task": 0.25}))
    results, doc = tmp_path / "results", tmp_path / "results.md"
    doc.write_text("# Results\n")
    proc = run_script("train.py", ["experiment=demo", "suite.resume=true", "suite.only=[classifier]",
                                   f"paths.output_dir={out}", f"paths.data_dir={tmp_path}/no_data",
                                   f"suite.results_dir={results}", f"+suite.results_doc={doc}",
                                   "hydra.run.dir=" + str(tmp_path / "h")], tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "['meta_learning'] have not finished" in proc.stdout
    assert json.loads((out / "demo.json").read_text())["same_task"]["classifier"] == 0.25
    assert not results.exists() and doc.read_text() == "# Results\n"


def test_a_rerun_that_fails_leaves_no_finished_looking_column(tmp_path):
    out = tmp_path / "demo"
    (out / "classifier").mkdir(parents=True)
    (out / "classifier" / "metrics.json").write_text(json.dumps({"test/miou_same_task": 0.25}))
    (out / "classifier" / "suite_column.json").write_text(json.dumps({"wall_s": 1.0}))
    proc = run_script("train.py", ["experiment=demo", "suite.only=[classifier]", f"paths.output_dir={out}",
                                   f"paths.data_dir={tmp_path}/data", "hydra.run.dir=" + str(tmp_path / "h"),
                                   'suite.columns.classifier=["model=classifier","model.lr=-1"]'], tmp_path)
    assert proc.returncode != 0 and "model.lr must be > 0" in proc.stderr
    # the old numbers are gone: a later suite.resume=true reruns the column instead of reading them
    assert not (out / "classifier" / "metrics.json").exists()
    assert not (out / "classifier" / "suite_column.json").exists()


def test_resume_reads_finished_columns_instead_of_training(tmp_path):
    """`suite.resume=true`: columns with a metrics.json are read back, not retrained (a finished
    column would take minutes; this run takes seconds and still writes the table)."""
    out = tmp_path / "demo"
    for column, value in (("classifier", 0.25), ("meta_learning", 0.5)):
        (out / column).mkdir(parents=True)
        metrics = {"test/miou_same_task": value, "test/miou_unseen_task": value / 2,
                   "test/miou_same_task_std": 0.01, "test/miou_smoothed_same_task": value + 0.1}
        if column == "meta_learning":  # what decoding=auto chose from
            metrics.update({"test/val_miou_smoothed_viterbi": 0.625, "test/val_miou_smoothed_segments": 0.75})
        (out / column / "metrics.json").write_text(json.dumps(metrics))
    proc = run_script("train.py", ["experiment=demo", "suite.resume=true", f"paths.output_dir={out}",
                                   f"paths.data_dir={tmp_path}/no_data", "hydra.run.dir=" + str(tmp_path / "h")],
                      tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "already finished" in proc.stdout
    record = json.loads((out / "demo.json").read_text())
    assert record["same_task"] == {"classifier": 0.25, "meta_learning": 0.5, "meta_learning_std": 0.01,
                                   "smoothed": pytest.approx(0.6)}
    assert record["unseen_task"]["meta_learning"] == 0.25
    assert "- meta_learning: test/val_miou_smoothed_segments: 0.7500" in proc.stdout  # under the table
    assert "- meta_learning: test/val_miou_smoothed_viterbi: 0.6250" in proc.stdout
    assert not (tmp_path / "no_data").exists()  # nothing was generated or trained


def test_resume_continues_a_column_stopped_mid_training_from_its_last_checkpoint(tmp_path):
    """A column with a last.ckpt but no metrics.json (the process was stopped) continues from the
    checkpoint's step instead of starting over."""
    out = tmp_path / "demo"
    tiny = [o.replace("+data.dataset_overrides", "data.dataset_overrides") for o in TINY_REACHER]  # demo has the key
    base = tiny + ["experiment=demo", "suite.only=[classifier]", f"paths.output_dir={out}",
                   f"paths.data_dir={tmp_path}/data", "hydra.run.dir=" + str(tmp_path / "h"), "test=false"]

    def classifier_steps(steps):
        return [f'suite.columns.classifier=["model=classifier","trainer.max_steps={steps}","trainer.val_check_interval=2"]']

    first = run_script("train.py", base + classifier_steps(2), tmp_path, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    (out / "classifier" / "metrics.json").unlink()  # as if stopped after the checkpoint at step 2
    # continued in another folder, as when a column is assembled from another run's checkpoint
    moved = tmp_path / "moved"
    out.rename(moved)
    column = moved / "classifier"
    base = [o.replace(f"paths.output_dir={out}", f"paths.output_dir={moved}") for o in base]
    # the stopped process had logged two steps past its checkpoint, which the resumed run logs again
    with open(column / "csv" / "metrics.csv", newline="") as f:
        header = next(csv.reader(f))
    with open(column / "csv" / "metrics.csv", "a", newline="") as f:
        csv.DictWriter(f, fieldnames=header).writerows([{"epoch": 0, "step": s, "train/loss": 99.0} for s in (2, 3)])
    # tested this time: its new test/* keys make Lightning rewrite the restored file under a wider header
    second = run_script("train.py", base + classifier_steps(4) + ["suite.resume=true", "test=true"], tmp_path, timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming from" in second.stdout
    last = column / "checkpoints" / "last.ckpt"
    assert f"Restoring states from the checkpoint path at {last}" in second.stdout + second.stderr
    assert json.loads((column / "suite_column.json").read_text())["resumed_from"] == str(last)
    assert torch.load(last, weights_only=False)["global_step"] == 4  # overwritten, not beside it as last-v1.ckpt
    assert not list((column / "checkpoints").glob("last-v*.ckpt"))
    # the best save before the move is still tracked: one best file, not an untracked one beside a new one
    assert len(list((column / "checkpoints").glob("step_*.ckpt"))) == 1
    # the first process's rows up to the checkpoint are kept, those past it dropped; the second
    # logged only its own two training steps
    with open(column / "csv" / "metrics.csv", newline="") as f:
        trained = [(int(row["step"]), float(row["train/loss"])) for row in csv.DictReader(f) if row["train/loss"]]
    steps = [step for step, _ in trained]
    assert steps[:2] == [0, 1] and len(steps) == 4 and min(steps[2:]) >= 2, trained
    assert 99.0 not in [loss for _, loss in trained]
    assert (column / "metrics.json").is_file()
    with open(column / "csv" / "metrics.csv", newline="") as f:
        assert any(k.startswith("test/") for k in csv.DictReader(f).fieldnames)


def test_seeds_run_each_column_per_seed_except_the_shared_localizer(tmp_path):
    cfg, columns = _columns(["experiment=table2_localized"], tmp_path)
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        seeded = column_configs(cfg, ["experiment=table2_localized", "seed=0"], seed=3)
    assert seeded["localizer"][0] == tmp_path / "localizer" and seeded["localizer"][1].seed == 0
    clips_dir, clips = seeded["localizer_clips"]
    assert clips_dir == tmp_path / "seed_3" / "localizer_clips" and clips.seed == 3
    assert clips.paths.output_dir == str(clips_dir)
    assert clips.data.localizer_ckpt == str(tmp_path / "localizer/checkpoints/last.ckpt")  # the shared one
    assert seeded["gt_segmentation_bc"][1].callbacks.ppo_evaluation.ppo.seed == 3
    assert columns["localizer_clips"][0] == tmp_path / "localizer_clips"  # no seeds: as before
    with pytest.raises(ValueError, match="shared_columns"):
        _columns(["experiment=table2", "suite.shared_columns=[nope]"], tmp_path)


def test_mean_over_seeds_keeps_equal_values_and_spreads_the_rest():
    bodies = [{"localizer": {"subtask_0": 0.2, "subtask_1": None, "steps": 300}, "whole_task": 0.1},
              {"localizer": {"subtask_0": 0.6, "subtask_1": 0.5, "steps": 300}, "whole_task": 0.3}]
    merged = mean_over_seeds(bodies)
    cell = merged["localizer"]
    assert cell["subtask_0"] == pytest.approx(0.4) and cell["subtask_0_seed_std"] == pytest.approx(0.2 * 2**0.5)  # ddof 1
    assert cell["subtask_0_per_seed"] == [0.2, 0.6]
    assert cell["subtask_1"] == 0.5 and cell["subtask_1_per_seed"] == [None, 0.5]  # a missing seed is skipped
    assert "subtask_1_seed_std" not in cell  # one seed has it: no spread to show
    assert cell["steps"] == 300 and "steps_seed_std" not in cell
    assert merged["whole_task"] == pytest.approx(0.2) and merged["whole_task_per_seed"] == [0.1, 0.3]
    assert mean_over_seeds([{"x_std": 0.1}, {"x_std": 0.3}]) == {"x_std": pytest.approx(0.2)}
    # a rate equal in every seed is still measured: it gets its spread (0) like the others
    assert mean_over_seeds([{"rate": 0.0}, {"rate": 0.0}])["rate_seed_std"] == 0.0
    assert mean_over_seeds(bodies[:1]) == bodies[0]  # one seed: unchanged
    record = {"command": "python train.py experiment=table2 suite.seeds=[0,1]", "seeds": [0, 1], "wall_s": 1.0,
              "machine": "2-core CPU"}
    markdown = table2_markdown("table2", merged, record, {})
    assert "| localizer | 0.4000 ± 0.2828 | 0.5000 (n=1) | 0.8533 | 0.6800 | 300 |" in markdown
    assert "**0.2000 ± 0.1414**" in markdown and "whole_task_per_seed" not in markdown


def test_seeds_read_back_give_the_mean_and_spread_in_json_and_markdown(tmp_path):
    """`suite.seeds=[0,1]` with a shared classifier and both seeds' meta-learning columns finished:
    the record is their mean ± std, and the shared column's time counts once."""
    out = tmp_path / "demo"

    def finished(folder, value, wall_s):
        folder.mkdir(parents=True)
        metrics = {"test/miou_same_task": value, "test/miou_unseen_task": value / 2, "test/miou_same_task_std": 0.01}
        (folder / "metrics.json").write_text(json.dumps(metrics))
        (folder / "suite_column.json").write_text(json.dumps({"wall_s": wall_s}))

    finished(out / "classifier", 0.25, 10.0)
    for seed, value in ((0, 0.2), (1, 0.4)):
        finished(out / f"seed_{seed}" / "meta_learning", value, 1.0 + seed)
    proc = run_script("train.py", ["experiment=demo", "suite.resume=true", "suite.seeds=[0,1]", "+suite.shared_columns=[classifier]",
                                   f"paths.output_dir={out}", f"paths.data_dir={tmp_path}/no_data",
                                   "hydra.run.dir=" + str(tmp_path / "h")], tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((out / "demo.json").read_text())
    assert record["seeds"] == [0, 1] and record["shared_seed"] == 0
    row = record["same_task"]
    assert row["meta_learning"] == pytest.approx(0.3) and row["meta_learning_seed_std"] == pytest.approx(0.1 * 2**0.5)
    assert row["meta_learning_per_seed"] == [0.2, 0.4] and row["meta_learning_std"] == 0.01
    assert row["classifier"] == 0.25 and row["classifier_seed_std"] == 0.0  # both seeds read the shared one
    assert record["column_wall_s"] == {"classifier": 10.0, "seed_0/meta_learning": 1.0, "seed_1/meta_learning": 2.0}
    assert record["wall_s"] == 13.0
    assert "| same_task | 0.2500 ± 0.0000 | 0.4820 | 0.3000 ± 0.1414 |" in proc.stdout
    assert not (out / "seed_0" / "classifier").exists() and not (tmp_path / "no_data").exists()


@pytest.mark.parametrize("experiment", ["demo", "table1_a", "table1_a_recolored", "table1_b", "table1_b_recolored", "table1_c"])
def test_table1_experiments_compose_both_columns(experiment, tmp_path):
    cfg, columns = _columns([f"experiment={experiment}"], tmp_path)
    assert cfg.suite.kind == "table1" and set(cfg.suite.panel) <= set(paper.TABLE1)
    classifier, meta = columns["classifier"][1], columns["meta_learning"][1]
    assert classifier.model._target_.endswith("ClassifierLocalizer")
    assert meta.model._target_.endswith("MetaLocalizer")
    assert meta.model.init_from == str(tmp_path / "classifier/checkpoints/last.ckpt")
    assert classifier.data.preset == meta.data.preset == cfg.suite.panel
    if experiment != "demo":  # the panels' recipe: head-only second order, decoding chosen on validation
        assert meta.model.inner_params == "head" and meta.model.first_order is False
        assert meta.model.decoding == "auto"
    # preset c validates on its test videos (no training video to spare): no checkpoint chosen there
    monitors = {classifier.callbacks.model_checkpoint.monitor, meta.callbacks.model_checkpoint.monitor}
    assert monitors == ({None} if experiment == "table1_c" else {"val/miou"})


@pytest.mark.parametrize("panel, max_steps", [("a", 1200), ("b", 600)])
def test_table1_recolored_recolours_only_the_meta_learning_column(panel, max_steps, tmp_path):
    _, plain = _columns([f"experiment=table1_{panel}"], tmp_path)
    cfg, recolored = _columns([f"experiment=table1_{panel}_recolored"], tmp_path)
    assert cfg.suite.name == f"table1_{panel}_recolored" and cfg.suite.panel == panel
    assert recolored["meta_learning"][1].data.recolor_targets == 0.5
    assert plain["meta_learning"][1].data.recolor_targets == 0.0
    # panel b drops its validation set over unused colours: those hues would leave recolouring
    # only narrow windows around the training hues
    dropped = {"unseen_val_colors": None} if panel == "b" else {}
    # the classifier's labels are colours: its column stays the plain panel's (but for dropped)
    assert OmegaConf.to_container(recolored["classifier"][1].data) == \
        {**OmegaConf.to_container(plain["classifier"][1].data), **dropped}
    same = OmegaConf.to_container(recolored["meta_learning"][1].data)
    # and a DataLoader worker renders the recoloured episodes
    assert same["num_workers"] == 1
    assert {**same, "recolor_targets": 0.0, "num_workers": 0} == \
        {**OmegaConf.to_container(plain["meta_learning"][1].data), **dropped}
    assert recolored["meta_learning"][1].trainer == plain["meta_learning"][1].trainer
    assert plain["meta_learning"][1].trainer.max_steps == max_steps


def test_head_only_maml_is_maml_cnn3d_with_the_head_recipe():
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        full = compose(config_name="train", overrides=["model=maml_cnn3d"]).model
        head = compose(config_name="train", overrides=["model=maml_cnn3d_head"]).model
    recipe = {"inner_params": "head", "first_order": False, "inner_lr": 0.05, "inner_steps": 5, "decoding": "auto"}
    assert {key: head[key] for key in recipe} == recipe
    assert {key: value for key, value in head.items() if key not in recipe} == \
        {key: value for key, value in full.items() if key not in recipe}
    assert any(full[key] != value for key, value in recipe.items())


def test_table1_lists_what_the_meta_learning_column_chose_on_validation():
    meta = {"test/val_miou_smoothed_segments": 0.9, "test/viterbi_penalty": 2.0, "test/eval_symmetries": 8.0,
            "test/val_miou_symmetries_1": 0.76, "test/val_miou_symmetries_8": 0.80, "test/miou_same_task": 0.8}
    extra = table1_extra({"meta_learning": meta, "classifier": {"test/eval_symmetries": 1.0}})
    assert extra == {f"meta_learning: {key}": value for key, value in meta.items() if key != "test/miou_same_task"}


EXPERIMENTS = sorted(p.stem for p in (ROOT / "configs" / "experiment").glob("*.yaml"))


def _suite(experiment, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="train", overrides=[f"experiment={experiment}", *overrides]).get("suite")


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiments_suite_passes_its_own_check(experiment):
    suite = _suite(experiment)
    if suite is not None:
        check_suite(suite)


@pytest.mark.parametrize(("experiment", "override", "expected"), [
    ("table1_a", "suite.kind=tabel1", r"suite.kind: expected one of \('table1', 'table2'\), got 'tabel1'"),
    ("table1_a", "suite.panel=A", r"suite.panel: expected one of \['a', 'b', 'c'"),
    ("table2", "suite.whole_task_column=localiser_clips", r"suite.whole_task_column: no column\(s\) \['localiser_clips'\]"),
    ("table2", "suite.sources.gt_segmentation.column=gt_clip", r"suite.sources.gt_segmentation.column: no column\(s\) \['gt_clip'\]"),
    ("table2", "suite.shared_columns=[localiser]", r"suite.shared_columns: no column\(s\) \['localiser'\]"),
    ("table1_a", "suite.only=[clasifier]", r"suite.only: no column\(s\) \['clasifier'\] in experiment table1_a; it has \['classifier', 'meta_learning'\]"),
    ("table1_a_recolored", "+suite.extra_overrides.meta='[data.augment=false]'", r"suite.extra_overrides: no column\(s\) \['meta'\]"),
    ("table1_a", "suite.seeds=[0,1,0]", r"suite.seeds: each seed once, got \[0, 1, 0\]"),
])
def test_suite_typos_are_found_before_any_column_trains(experiment, override, expected):
    with pytest.raises(LfoInputError, match=expected):
        check_suite(_suite(experiment, override))


def test_a_suite_typo_stops_train_py_before_any_column_trains(tmp_path):
    proc = run_script("train.py", ["experiment=table1_a", "suite.panel=A", f"paths.output_dir={tmp_path / 'out'}",
                                   f"paths.data_dir={tmp_path / 'data'}"], tmp_path, timeout=120)
    assert proc.returncode != 0 and "error: suite.panel: expected one of ['a', 'b', 'c'" in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "out" / "classifier").exists()


def test_a_placeholder_that_names_no_column_is_a_one_line_error(tmp_path):
    override = 'suite.columns.meta_learning=["model=maml_cnn3d_head","model.init_from={clasifier}/checkpoints/last.ckpt"]'
    with pytest.raises(LfoInputError, match=r"suite.columns.meta_learning .*'clasifier'.*columns: \['classifier', 'meta_learning'\]"):
        _columns(["experiment=table1_a", override], tmp_path)
