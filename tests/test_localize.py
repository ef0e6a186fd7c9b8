"""`python -m lfo.localize` on small videos written with opencv from the reacher renderer, with a
checkpoint from a tiny real meta-training run (MetaLocalizer, MAML first order, 2 steps)."""

import csv
import json
import subprocess
import sys

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from lfo import localize as loc
from lfo import runs
from lfo.callbacks.segmentation_plots import SegmentationPlots
from lfo.data.episodes import (
    EpisodeDataset,
    EvaluationDataset,
    SnippetVideo,
    collate_episodes,
    evaluation_pairs,
    snippet_windows,
)
from lfo.envs.experts import ReachingExpert
from lfo.envs.reacher import MultiReacherEnv
from lfo.models.meta_localizer_module import MetaLocalizer

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _render(goal_sequence, seed):
    """(frames (T, 64, 64, 3) uint8 RGB, per-frame target index) of the scripted expert reaching the goals."""
    env = MultiReacherEnv(n_targets=4, goal_sequence=goal_sequence)
    expert = ReachingExpert()
    try:
        obs, info = env.reset(seed=seed)
        frames, labels = [env.render()], [info["target"]]
        for _ in range(400):
            obs, _, terminated, _, info = env.step(expert.act(obs))
            if terminated:
                break
            frames.append(env.render())
            labels.append(info["target"])
    finally:
        env.close()
    return np.stack(frames), np.asarray(labels, dtype=np.int64)


def _write_video(path, frames, size=None, fourcc="mp4v"):
    height, width = size or frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30, (width, height))
    assert writer.isOpened()
    for frame in frames:
        frame = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        if (height, width) != frame.shape[:2]:
            frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_LINEAR)
        writer.write(frame)
    writer.release()
    return path


def _segments_json(path, frame_labels, names=("reach A", "reach B")):
    """Boundaries file of per-frame labels: one segment per run, named by target index."""
    change = np.flatnonzero(np.diff(frame_labels)) + 1
    starts, ends = np.r_[0, change], np.r_[change, len(frame_labels)]
    rows = [{"start": int(s), "end": int(e), "label": names[frame_labels[s]]} for s, e in zip(starts, ends)]
    path.write_text(json.dumps(rows))
    return path


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Rendered videos, their files, and a checkpoint of a 2-step meta-training run."""
    root = tmp_path_factory.mktemp("localize")
    rendered = [_render(order, seed) for seed, order in enumerate([(0, 1), (1, 0), (0, 1), (1, 0)])]
    videos = [SnippetVideo.from_frames(frames, labels, task_id=0) for frames, labels in rendered]
    train = torch.utils.data.DataLoader(EpisodeDataset(videos[:3], episodes_per_epoch=2, seed=0),
                                        batch_size=1, collate_fn=collate_episodes)
    val = torch.utils.data.DataLoader(EvaluationDataset(videos, evaluation_pairs(videos, repeats=1, max_pairs_per_task=2)),
                                      batch_size=2, collate_fn=collate_episodes)
    L.seed_everything(0)
    module = MetaLocalizer(net={"name": "cnn3d", "n_way": 2}, first_order=True, inner_steps=1, lr=1e-3)
    trainer = L.Trainer(
        max_steps=2, limit_val_batches=1, num_sanity_val_steps=0, inference_mode=False, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, default_root_dir=root,
        callbacks=[runs.RecordModuleClass(), SegmentationPlots(dirpath=str(root / "plots"), n_episodes=2)],
    )
    trainer.fit(module, train, val)
    ckpt = root / "meta.ckpt"
    trainer.save_checkpoint(ckpt)

    (demo_frames, demo_labels), (target_frames, target_labels), (other_frames, _) = rendered[:3]
    return {
        "root": root,
        "ckpt": ckpt,
        "demo": _write_video(root / "demo.mp4", demo_frames),
        "boundaries": _segments_json(root / "demo.json", demo_labels),
        "target": _write_video(root / "target.mp4", target_frames),
        "target_boundaries": _segments_json(root / "target.json", target_labels),
        "target_frames": target_frames,
        # another frame size and container: resized on reading
        "other": _write_video(root / "other.avi", other_frames, size=(80, 96), fourcc="MJPG"),
        "n_other_frames": len(other_frames),
    }


def _config(ws, out_dir, **overrides):
    fields = dict(ckpt_path=str(ws["ckpt"]), demo=str(ws["demo"]), boundaries=str(ws["boundaries"]),
                  targets=[str(ws["target"]), str(ws["other"])], target_boundaries=[str(ws["target_boundaries"]), None],
                  out_dir=str(out_dir))
    fields.update(overrides)
    return loc.LocalizeConfig(**fields)


def test_meta_training_run_wrote_barcodes_through_the_callback(workspace):
    assert sorted(p.name for p in (workspace["root"] / "plots").iterdir()) == [
        "val_barcode_ep0_step000002.png", "val_barcode_ep1_step000002.png",
    ]


def test_localize_writes_snippet_labels_segments_and_barcodes(workspace, tmp_path):
    summary = loc.localize(_config(workspace, tmp_path))
    assert summary["labels"] == ["reach A", "reach B"] and summary["algorithm"] == "maml"
    assert any("other.avi: frames resized from 80x96 to 64x64" in note for note in summary["notes"])
    assert not any("target.mp4" in note for note in summary["notes"])
    target, other = summary["targets"]
    assert 0.0 <= target["accuracy"] <= 1.0 and 0.0 <= target["miou"] <= 1.0
    assert "accuracy" not in other

    n_frames = len(workspace["target_frames"])
    expected_starts, _ = snippet_windows(np.zeros(n_frames), 16, 8)
    with open(tmp_path / "target_snippets.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["start_frame"]) for r in rows] == expected_starts.tolist()
    assert {r["label"] for r in rows} <= {"reach A", "reach B"}
    for row in rows:
        probs = [float(row["p_reach A"]), float(row["p_reach B"])]
        assert sum(probs) == pytest.approx(1.0, abs=1e-3)
        assert row["label"] == ["reach A", "reach B"][int(np.argmax(probs))]

    segments = json.loads((tmp_path / "target_segments.json").read_text())
    assert segments["n_frames"] == n_frames and segments["fps"] == pytest.approx(30.0)
    spans = segments["segments"]
    # the merged segments tile the snippets' frames without gaps or overlaps
    assert spans[0]["start"] == 0 and spans[-1]["end"] == int(expected_starts[-1]) + 16
    assert all(a["end"] == b["start"] for a, b in zip(spans, spans[1:]))
    assert [s["label"] for s in spans] == [rows[s["first_snippet"]]["label"] for s in spans]

    for name in ("target_barcode.png", "other_barcode.png"):
        assert cv2.imread(str(tmp_path / name)) is not None
    other_rows = (tmp_path / "other_snippets.csv").read_text().strip().splitlines()
    assert len(other_rows) - 1 == len(snippet_windows(np.zeros(workspace["n_other_frames"]), 16, 8)[0])
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


def test_localize_labels_match_the_modules_own_one_shot_prediction(workspace, tmp_path):
    loc.localize(_config(workspace, tmp_path, targets=[str(workspace["target"])], target_boundaries=None))
    module = runs.load_module(workspace["ckpt"])
    demo = loc.read_video(workspace["demo"], (64, 64))
    segments = loc.read_boundaries(workspace["boundaries"])
    starts, labels = snippet_windows(segments.frame_labels(len(demo.frames), segments.names), 16, 8)
    target = loc.read_video(workspace["target"], (64, 64))
    target_starts, _ = snippet_windows(np.zeros(len(target.frames)), 16, 8)
    probs = module.localize(loc.snippets_of(demo.frames, starts, 16, torch.device("cpu")), torch.as_tensor(labels),
                            loc.snippets_of(target.frames, target_starts, 16, torch.device("cpu")))
    with open(tmp_path / "target_snippets.csv") as f:
        written = np.array([[float(r["p_reach A"]), float(r["p_reach B"])] for r in csv.DictReader(f)])
    np.testing.assert_allclose(written, probs.numpy(), atol=1e-4)


def test_smoothed_labels_need_a_named_decoding_for_a_checkpoint_chosen_at_test_time(workspace, tmp_path):
    checkpoint = torch.load(workspace["ckpt"], weights_only=False)
    checkpoint["hyper_parameters"]["decoding"] = "auto"  # as table1_a's meta-learning column saves it
    auto = tmp_path / "auto.ckpt"
    torch.save(checkpoint, auto)
    one_target = dict(targets=[str(workspace["target"])], target_boundaries=None)
    with pytest.raises(loc.LocalizeError, match="decoding is 'auto'.*name one of"):
        loc.localize(_config(workspace, tmp_path / "a", ckpt_path=str(auto), smoothed=True, **one_target))
    summary = loc.localize(_config(workspace, tmp_path / "b", ckpt_path=str(auto), smoothed=True, decoding="segments",
                                   **one_target))
    assert summary["decoding"] == "segments"
    with open(tmp_path / "b" / "target_snippets.csv") as f:
        labels = [r["label"] for r in csv.DictReader(f)]
    assert sum(a != b for a, b in zip(labels, labels[1:])) <= 1  # each of the 2 steps one run
    assert loc.localize(_config(workspace, tmp_path / "c", ckpt_path=str(auto), **one_target))["decoding"] == "argmax"
    with pytest.raises(loc.LocalizeError, match="decoding: expected null or one of"):
        loc.localize(_config(workspace, tmp_path / "d", smoothed=True, decoding="mode", **one_target))


def test_auto_settings_that_a_checkpoint_does_not_store_are_named_in_the_notes(workspace, tmp_path):
    checkpoint = torch.load(workspace["ckpt"], weights_only=False)
    checkpoint["hyper_parameters"]["none_threshold"] = "auto"  # switch_penalty is "auto" already (the default)
    auto = tmp_path / "auto.ckpt"
    torch.save(checkpoint, auto)
    one_target = dict(targets=[str(workspace["target"])], target_boundaries=None)
    summary = loc.localize(_config(workspace, tmp_path / "a", ckpt_path=str(auto), smoothed=True, decoding="viterbi",
                                   **one_target))
    assert summary["switch_penalty"] == 2.0
    assert any("switch_penalty is 'auto'" in note and "uses 2.0" in note for note in summary["notes"])
    assert any("none_threshold is 'auto'" in note for note in summary["notes"])
    # a decoding without a penalty: no penalty recorded, no note on it
    summary = loc.localize(_config(workspace, tmp_path / "b", smoothed=True, decoding="segments", **one_target))
    assert summary["switch_penalty"] is None and not any("'auto'" in note for note in summary["notes"])


def test_read_video_gives_rgb_frames_and_resizes(tmp_path):
    red = np.zeros((20, 48, 40, 3), dtype=np.uint8)
    red[..., 0] = 255
    video = loc.read_video(_write_video(tmp_path / "red.avi", red, fourcc="MJPG"), (64, 64))
    assert video.frames.shape == (20, 64, 64, 3) and video.original_size == (48, 40) and video.resized
    assert video.frames[..., 0].mean() > 200 and video.frames[..., 2].mean() < 50


def test_unreadable_or_missing_video_is_a_clear_error(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video")
    with pytest.raises(loc.LocalizeError, match=r"broken.mp4: opencv cannot open"):
        loc.read_video(broken, (64, 64))
    with pytest.raises(loc.LocalizeError, match="absent.mp4: video file not found"):
        loc.read_video(tmp_path / "absent.mp4", (64, 64))


def test_boundaries_from_csv_and_json_agree(tmp_path):
    (tmp_path / "b.csv").write_text("start,end,label\n40,90,green\n0,40,orange\n")
    (tmp_path / "b.json").write_text(json.dumps({"segments": [{"start": 0, "end": 40, "label": "orange"},
                                                              {"start": 40.0, "end": 90, "label": "green"}]}))
    from_csv, from_json = loc.read_boundaries(tmp_path / "b.csv"), loc.read_boundaries(tmp_path / "b.json")
    assert (from_csv.starts, from_csv.ends, from_csv.labels) == ([0, 40], [40, 90], ["orange", "green"])
    assert (from_json.starts, from_json.ends, from_json.labels) == (from_csv.starts, from_csv.ends, from_csv.labels)
    labels = from_csv.frame_labels(100, from_csv.names)
    assert labels[:40].tolist() == [0] * 40 and labels[40:90].tolist() == [1] * 50 and labels[90:].tolist() == [-1] * 10
    # a spreadsheet's "CSV UTF-8" starts with a byte-order mark
    (tmp_path / "bom.csv").write_text("start,end,label\n40,90,green\n0,40,orange\n", encoding="utf-8-sig")
    from_bom = loc.read_boundaries(tmp_path / "bom.csv")
    assert (from_bom.starts, from_bom.ends, from_bom.labels) == (from_csv.starts, from_csv.ends, from_csv.labels)
    (tmp_path / "utf16.csv").write_text("start,end,label\n0,40,orange\n", encoding="utf-16")
    with pytest.raises(loc.LocalizeError, match=r"utf16.csv: not UTF-8 text"):
        loc.read_boundaries(tmp_path / "utf16.csv")


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("overlap.csv", "start,end,label\n0,50,a\n40,90,b\n", "overlap"),
        ("backwards.json", '[{"start": 30, "end": 10, "label": "a"}]', "0 <= start < end"),
        ("fraction.json", '[{"start": 0.5, "end": 10, "label": "a"}]', "whole frame number"),
        ("nolabel.csv", "start,end\n0,10\n", r"lacks \['label'\]"),
        ("words.csv", "start,end,label\nzero,10,a\n", "'start' must be a frame number"),
        ("object.json", '{"steps": []}', "expected a list"),
        ("bad.json", "{", "not valid JSON"),
        ("steps.txt", "0 10 a", "must be a .json or .csv"),
    ],
)
def test_bad_boundaries_are_clear_errors(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(loc.LocalizeError, match=message) as error:
        loc.read_boundaries(tmp_path / name)
    assert name in str(error.value)


def test_boundaries_outside_the_video_are_a_clear_error(workspace, tmp_path):
    boundaries = tmp_path / "long.csv"
    boundaries.write_text("start,end,label\n0,60,orange\n60,5000,green\n")
    with pytest.raises(loc.LocalizeError, match=r"long.csv: segment 1 \[60, 5000\) lies outside .*demo.mp4, which has \d+ frames"):
        loc.localize(_config(workspace, tmp_path / "out", boundaries=str(boundaries)))
    assert not (tmp_path / "out").exists()


def test_demo_steps_must_fit_the_checkpoint(workspace, tmp_path):
    too_many = tmp_path / "three.csv"
    too_many.write_text("start,end,label\n0,40,a\n40,80,b\n80,120,c\n")
    with pytest.raises(loc.LocalizeError, match="3 distinct labels .* 2-way"):
        loc.localize(_config(workspace, tmp_path, boundaries=str(too_many)))
    too_short = tmp_path / "short.csv"
    too_short.write_text("start,end,label\n0,60,a\n60,70,b\n")
    with pytest.raises(loc.LocalizeError, match=r"steps \['b'\] are shorter than one 16-frame snippet"):
        loc.localize(_config(workspace, tmp_path, boundaries=str(too_short)))


def test_a_demo_with_fewer_steps_than_the_checkpoint_predicts_only_its_own(workspace, tmp_path):
    one_step = tmp_path / "one.csv"
    one_step.write_text("start,end,label\n0,60,reach A\n")
    summary = loc.localize(_config(workspace, tmp_path, boundaries=str(one_step), targets=[str(workspace["target"])],
                                   target_boundaries=None))
    assert any("the demo has 1 steps, the checkpoint 2-way" in note for note in summary["notes"])
    with open(tmp_path / "target_snippets.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["label"] for r in rows} == {"reach A"} and [k for k in rows[0] if k.startswith("p_")] == ["p_reach A"]


def test_a_classifier_checkpoint_localizes_any_number_of_steps(workspace, tmp_path):
    """The classifier baseline labels by the nearest demo snippet: a demo with more steps than a
    2-way meta-trained head allows is fine, and the demo's own video gets its steps back."""
    from lfo.models.classifier_module import ClassifierLocalizer

    torch.manual_seed(0)
    module = ClassifierLocalizer({"name": "cnn3d", "n_way": 2})
    ckpt = tmp_path / "classifier.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__,
                runs.MODULE_CLASS_KEY: "lfo.models.classifier_module.ClassifierLocalizer"}, ckpt)
    three = tmp_path / "three.csv"
    three.write_text("start,end,label\n0,40,a\n40,80,b\n80,120,c\n")
    summary = loc.localize(_config(workspace, tmp_path, ckpt_path=str(ckpt), boundaries=str(three),
                                   targets=[str(workspace["demo"])], target_boundaries=[str(three)]))
    assert summary["algorithm"] == "nearest_demo_snippet" and summary["labels"] == ["a", "b", "c"]
    (own,) = summary["targets"]
    with open(tmp_path / "demo_snippets.csv") as f:
        rows = list(csv.DictReader(f))
    # windows wholly inside a step match their own copy in the demo (those across a boundary are not in it)
    windows = [(int(r["start_frame"]), r["label"]) for r in rows]
    inside = [(label, "abc"[start // 40]) for start, label in windows if start // 40 == (start + 15) // 40 and start + 16 <= 120]
    assert len(inside) >= 9 and all(label == step for label, step in inside)
    assert own["miou"] > 0.5


class _NotALocalizer(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)


def test_a_checkpoint_of_the_wrong_kind_is_a_clear_error(workspace, tmp_path):
    checkpoint = {"state_dict": _NotALocalizer().state_dict(), "hyper_parameters": {},
                  runs.MODULE_CLASS_KEY: f"{__name__}._NotALocalizer", "pytorch-lightning_version": L.__version__}
    torch.save(checkpoint, tmp_path / "other.ckpt")
    with pytest.raises(loc.LocalizeError, match="a _NotALocalizer checkpoint, expected MetaLocalizer or ClassifierLocalizer"):
        loc.localize(_config(workspace, tmp_path, ckpt_path=str(tmp_path / "other.ckpt")))
    torch.save({"state_dict": {}}, tmp_path / "foreign.ckpt")
    with pytest.raises(loc.LocalizeError, match="no 'lfo_module_class' entry"):
        loc.localize(_config(workspace, tmp_path, ckpt_path=str(tmp_path / "foreign.ckpt")))


def test_merge_into_segments_meets_in_the_shared_frames():
    starts = np.array([0, 8, 16, 24, 32])
    merged = loc.merge_into_segments(np.array([0, 0, 1, 1, -1]), starts, 16, ["a", "b"], fps=10.0)
    assert [(s["label"], s["start"], s["end"]) for s in merged] == [("a", 0, 20), ("b", 20, 36), ("none", 36, 48)]
    assert merged[1]["start_s"] == 2.0 and merged[1]["end_s"] == 3.6


def _cli_args(ws, out_dir):
    return [f"ckpt_path={ws['ckpt']}", f"demo={ws['demo']}", f"boundaries={ws['boundaries']}",
            f"targets=[{ws['target']}]", f"target_boundaries=[{ws['target_boundaries']}]", f"out_dir={out_dir}"]


def test_command_line_arguments(workspace, tmp_path, capsys):
    args = _cli_args(workspace, tmp_path / "cli")
    assert loc.main(args) == 0
    printed = capsys.readouterr().out
    assert "target.mp4: " in printed and "accuracy" in printed and (tmp_path / "cli" / "target_segments.json").is_file()
    assert loc.main([f"ckpt_path={workspace['ckpt']}", "demo=x.mp4"]) == 2
    assert "missing required arguments: boundaries=..., targets=..." in capsys.readouterr().err
    assert loc.main(args + ["colour=red"]) == 2
    assert "colour" in capsys.readouterr().err
    assert loc.main(args[:1] + ["demo=absent.mp4"] + args[2:]) == 2
    assert "absent.mp4: video file not found" in capsys.readouterr().err
    assert loc.main(["--help"]) == 0 and "python -m lfo.localize" in capsys.readouterr().out


@pytest.mark.slow
def test_documented_command_runs_as_a_module(workspace, tmp_path):
    done = subprocess.run([sys.executable, "-m", "lfo.localize", *_cli_args(workspace, tmp_path / "cli")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "target.mp4: " in done.stdout and (tmp_path / "cli" / "target_barcode.png").is_file()
