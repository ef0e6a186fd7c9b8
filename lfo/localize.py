"""Localize the steps of your own videos with a meta-trained checkpoint.

    python -m lfo.localize ckpt_path=logs/train/runs/<run>/checkpoints/last.ckpt \\
        demo=demo.mp4 boundaries=demo.json targets=[a.mp4,b.mp4] out_dir=localized

The demo is one video of the task with its steps marked; every target is another video of the
same task. The model adapts on the demo's snippets (MAML or Reptile, as it was meta-trained; a
classifier keeps their features), then labels each target snippet with one of the demo's steps.
Options (key=value, Hydra style):

    ckpt_path           a localizer checkpoint written by train.py (required): meta-trained
                        (model=maml_cnn3d, reptile_cnn3d) or the classifier baseline
                        (model=classifier: each snippet takes the nearest demo snippet's label)
    demo                the demo video, any file opencv reads (mp4, avi) (required)
    boundaries          the demo's steps, JSON or CSV, in frames, end exclusive (required):
                        JSON  [{"start": 0, "end": 120, "label": "reach orange"}, ...]
                              (or {"segments": [...]}, the format this command writes)
                        CSV   a header row start,end,label then one row per step
                        Frames outside every step are "none of the above" and not trained on.
    targets             a list of videos to label (required)
    target_boundaries   optional list, one boundaries file per target (or null entries): the
                        ground truth, drawn in the barcode and scored (accuracy, mIoU)
    out_dir             where the results go (default: localized)
    smoothed            true: temporal decoding of the predictions (the model's `decoding`)
    decoding            with smoothed=true, this decoding instead of the model's: viterbi, median
                        or segments (needed for a checkpoint trained with decoding=auto)
    device              auto (GPU when there is one), cpu, cuda, cuda:1, ...

For each target ``<name>``: ``<name>_snippets.csv`` (one row per 16-frame snippet at stride 8:
frames, label, confidence, class probabilities), ``<name>_segments.json`` (runs of one label
merged into frame ranges; the boundary between two runs is the middle of the frames their
snippets share) and ``<name>_barcode.png`` (demo, ground truth if given, prediction). Also
``summary.json``: the checkpoint, the labels, any notes (e.g. frames resized), per-target scores.

Frames of another size than the network's input (64x64) are resized with area interpolation,
and this is noted. A whole video is one batch (BatchNorm uses the statistics of each video, as in
training), so very long videos need memory in proportion.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch
from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from lfo import plots, runs
from lfo.data.episodes import NONE_LABEL, SNIPPET_STRIDE, extract_snippets, snippet_windows, to_unit_float
from lfo.decoding import DECODING_METHODS, stored_decoding
from lfo.metrics import segments_from_labels, snippet_accuracy, snippet_miou
from lfo.errors import LfoInputError


class LocalizeError(LfoInputError):
    """Bad input to the localize command; the message names the file, the key and what was expected."""


@dataclass
class LocalizeConfig:
    ckpt_path: str = MISSING
    demo: str = MISSING
    boundaries: str = MISSING
    targets: list[str] = MISSING
    target_boundaries: Optional[list[Optional[str]]] = None
    out_dir: str = "localized"
    smoothed: bool = False
    decoding: Optional[str] = None
    device: str = "auto"


@dataclass
class VideoFrames:
    path: Path
    frames: np.ndarray  # (T, H, W, 3) uint8 RGB, at the network's input size
    fps: float | None
    original_size: tuple[int, int]  # (height, width) as stored in the file

    @property
    def resized(self) -> bool:
        return self.original_size != tuple(self.frames.shape[1:3])


@dataclass
class Segments:
    """Steps of one video: label name per segment, frame ranges end exclusive."""

    starts: list[int]
    ends: list[int]
    labels: list[str]
    path: Path | None = None

    @property
    def names(self) -> list[str]:
        """The distinct labels, in order of first appearance: label id k is ``names[k]``."""
        return list(dict.fromkeys(self.labels))

    def frame_labels(self, n_frames: int, names: list[str]) -> np.ndarray:
        """Label id (index into ``names``) of every frame, -1 where no segment covers it."""
        labels = np.full(n_frames, NONE_LABEL, dtype=np.int64)
        for start, end, name in zip(self.starts, self.ends, self.labels):
            labels[start:end] = names.index(name) if name in names else NONE_LABEL
        return labels


# ----------------------------------------------------------------------------------------------
# Reading inputs


def read_video(path: str | Path, size: tuple[int, int]) -> VideoFrames:
    """Every frame of ``path`` as RGB uint8 at ``size`` (height, width); resized when it differs."""
    path = Path(path)
    if not path.is_file():
        raise LocalizeError(f"{path}: video file not found")
    capture = cv2.VideoCapture(str(path))
    frames, original = [], None
    try:
        if not capture.isOpened():
            raise LocalizeError(f"{path}: opencv cannot open this video (expected a readable mp4 or avi file)")
        fps = capture.get(cv2.CAP_PROP_FPS) or None
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            original = frame.shape[:2]
            if original != tuple(size):
                frame = cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise LocalizeError(f"{path}: opencv opened the file but decoded no frames (expected a readable mp4 or avi video)")
    return VideoFrames(path, np.stack(frames), fps, tuple(int(v) for v in original))


def _frame_index(value, path: Path, row: int, key: str) -> int:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise LocalizeError(f"{path}: segment {row}: '{key}' must be a frame number, got {value!r}") from None
    if not number.is_integer():
        raise LocalizeError(f"{path}: segment {row}: '{key}' must be a whole frame number, got {value!r}")
    return int(number)


def read_boundaries(path: str | Path) -> Segments:
    """Steps from JSON (a list of {start, end, label}, or {"segments": [...]}) or CSV (start,end,label)."""
    path = Path(path)
    if not path.is_file():
        raise LocalizeError(f"{path}: boundaries file not found")
    try:
        # utf-8-sig: spreadsheets save "CSV UTF-8" with a byte-order mark, which would prefix the first key
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        raise LocalizeError(f"{path}: not UTF-8 text ({error}); save the boundaries as UTF-8") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise LocalizeError(f"{path}: not valid JSON ({error})") from None
        rows = data.get("segments") if isinstance(data, dict) else data
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise LocalizeError(
                f"{path}: expected a list of {{'start', 'end', 'label'}} objects or {{'segments': [...]}}"
            )
    elif path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(io.StringIO(text)))
    else:
        raise LocalizeError(f"{path}: boundaries must be a .json or .csv file")
    if not rows:
        raise LocalizeError(f"{path}: no segments")
    starts, ends, labels = [], [], []
    for row_index, row in enumerate(rows):
        missing = [k for k in ("start", "end", "label") if row.get(k) in (None, "")]
        if missing:
            raise LocalizeError(f"{path}: segment {row_index} lacks {missing} (expected keys start, end, label)")
        start = _frame_index(row["start"], path, row_index, "start")
        end = _frame_index(row["end"], path, row_index, "end")
        if not 0 <= start < end:
            raise LocalizeError(f"{path}: segment {row_index}: expected 0 <= start < end, got start={start}, end={end}")
        starts.append(start)
        ends.append(end)
        labels.append(str(row["label"]))
    order = np.argsort(starts, kind="stable")
    starts, ends, labels = [starts[i] for i in order], [ends[i] for i in order], [labels[i] for i in order]
    for i in range(1, len(starts)):
        if starts[i] < ends[i - 1]:
            raise LocalizeError(
                f"{path}: segments overlap: [{starts[i - 1]}, {ends[i - 1]}) and [{starts[i]}, {ends[i]}) (frames, end exclusive)"
            )
    return Segments(starts, ends, labels, path)


def check_within(segments: Segments, video: VideoFrames) -> None:
    n_frames = len(video.frames)
    for i, (start, end) in enumerate(zip(segments.starts, segments.ends)):
        if end > n_frames:
            raise LocalizeError(
                f"{segments.path}: segment {i} [{start}, {end}) lies outside {video.path}, which has {n_frames} frames "
                f"(frames 0..{n_frames - 1}; 'end' is exclusive, at most {n_frames})"
            )


def load_localizer(ckpt_path: str | Path, device: torch.device, setting: str = "ckpt_path"):
    """The localizer of ``ckpt_path`` (a meta-trained MetaLocalizer, or a ClassifierLocalizer that
    labels by the nearest demo snippet), with its snippet length and frame size; ``setting`` names
    where the path came from, for errors."""
    from lfo.models.classifier_module import ClassifierLocalizer
    from lfo.models.components.cnn3d import SNIPPET_SHAPE
    from lfo.models.meta_localizer_module import MetaLocalizer

    try:
        module = runs.load_module(ckpt_path, expected=(MetaLocalizer, ClassifierLocalizer), setting=setting)
    except (TypeError, ValueError) as error:
        named = str(error) if isinstance(error, LfoInputError) else f"{setting}={ckpt_path}: {error}"  # name it once
        raise LocalizeError(f"{named} (this needs a localizer: model=maml_cnn3d, reptile_cnn3d or classifier)") from None
    net_name = module.hparams.net.get("name")
    if net_name != "cnn3d":
        raise LocalizeError(
            f"{setting}={ckpt_path}: holds a {net_name!r} network on precomputed features; "
            "lfo.localize needs a video network (net.name=cnn3d)"
        )
    channels = module.hparams.net.get("in_channels", SNIPPET_SHAPE[0])
    if channels != 3:
        raise LocalizeError(f"{setting}={ckpt_path}: expects {channels}-channel frames; videos give 3 (RGB)")
    module.to(device).eval()
    return module, SNIPPET_SHAPE[1], tuple(SNIPPET_SHAPE[2:])


# ----------------------------------------------------------------------------------------------
# Localizing


def snippets_of(frames: np.ndarray, starts: np.ndarray, length: int, device: torch.device) -> torch.Tensor:
    return to_unit_float(extract_snippets(frames, starts, length)).to(device)


def merge_into_segments(labels: np.ndarray, starts: np.ndarray, length: int, names: list[str], fps: float | None) -> list[dict]:
    """Runs of one snippet label -> frame ranges; two runs meet in the middle of the frames they share."""
    runs_ = segments_from_labels(labels)
    merged = []
    for i, run in enumerate(runs_):
        first = int(starts[run.start]) if i == 0 else merged[-1]["end"]
        if i + 1 < len(runs_):
            end_of_run = int(starts[run.end - 1]) + length
            start_of_next = int(starts[runs_[i + 1].start])
            last = (end_of_run + start_of_next) // 2
        else:
            last = int(starts[run.end - 1]) + length
        segment = {"start": first, "end": last, "label": _name(run.label, names), "label_id": run.label,
                   "first_snippet": run.start, "end_snippet": run.end}
        if fps:
            segment.update(start_s=round(first / fps, 3), end_s=round(last / fps, 3))
        merged.append(segment)
    return merged


def _name(label: int, names: list[str]) -> str:
    return "none" if label == NONE_LABEL else names[label]


def _snippet_table(starts, length, labels, probs, names) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["snippet", "start_frame", "end_frame", "label_id", "label", "confidence", *[f"p_{n}" for n in names]])
    for i, (start, label, row) in enumerate(zip(starts, labels, probs)):
        writer.writerow([i, int(start), int(start) + length, int(label), _name(int(label), names),
                         f"{row.max():.4f}", *[f"{p:.4f}" for p in row]])
    return out.getvalue()


def _output_stems(paths: list[Path]) -> list[str]:
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{i:02d}_{stem}" for i, stem in enumerate(stems)]  # two targets share a file name


def _resize_notes(video: VideoFrames) -> list[str]:
    if not video.resized:
        return []
    (h, w), (new_h, new_w) = video.original_size, video.frames.shape[1:3]
    return [f"{video.path}: frames resized from {h}x{w} to {new_h}x{new_w} (the network's input)"]


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except RuntimeError:
        raise LocalizeError(f"device: expected auto, cpu, cuda or cuda:<n>, got {name!r}") from None


@dataclass
class Demo:
    video: VideoFrames
    steps: Segments
    names: list[str]  # label id k is names[k]
    starts: np.ndarray  # first frame of each labelled snippet
    labels: np.ndarray  # its label id


def prepare_demo(cfg: LocalizeConfig, n_way: int | None, length: int, size: tuple[int, int]) -> Demo:
    """The demo video and its steps, checked against each other and the checkpoint (``n_way``: the
    most steps it can tell apart, None: any); its labelled snippets."""
    video = read_video(cfg.demo, size)
    steps = read_boundaries(cfg.boundaries)
    check_within(steps, video)
    names = steps.names
    if n_way is not None and len(names) > n_way:
        raise LocalizeError(
            f"{steps.path}: {len(names)} distinct labels {names}, but the checkpoint was meta-trained for "
            f"{n_way}-way episodes (at most {n_way} steps per demo)"
        )
    # like the training data: windows that mix two steps are dropped; frames outside every step are not trained on
    starts, labels = snippet_windows(steps.frame_labels(len(video.frames), names), length, SNIPPET_STRIDE)
    labelled = labels >= 0
    starts, labels = starts[labelled], labels[labelled]
    missing = sorted(set(range(len(names))) - set(labels.tolist()))
    if missing:
        raise LocalizeError(
            f"{steps.path}: steps {[names[k] for k in missing]} are shorter than one {length}-frame snippet "
            f"(no window of the demo lies within them); each step needs at least {length} frames"
        )
    return Demo(video, steps, names, starts, labels)


def _switch_penalty(module) -> float:
    """The Viterbi switch penalty ``module.label`` decodes with."""
    return float(getattr(module, "switch_penalty", module.hparams.get("switch_penalty")))


def _unstored_choice_notes(module, method: str) -> list[str]:
    """What a checkpoint's "auto" settings fall back to here: they are chosen on validation
    episodes when it is tested, and not stored in it (the test logs what was chosen)."""
    notes = []
    if module.hparams.get("none_threshold") == "auto":
        notes.append("the checkpoint's none_threshold is 'auto', chosen when it is tested and not stored: "
                     "no snippet is labelled none of the above here")
    if method == "viterbi" and module.hparams.get("switch_penalty") == "auto":
        notes.append(f"the checkpoint's switch_penalty is 'auto', chosen when it is tested and not stored: "
                     f"the Viterbi decoding uses {_switch_penalty(module)}")
    return notes


def label_target(module, adapted, frames: np.ndarray, n_labels: int, length: int, method: str, device):
    """Snippet starts, labels (decoded with ``method``) and class probabilities over the demo's
    ``n_labels`` steps."""
    starts, _ = snippet_windows(np.zeros(len(frames), dtype=np.int64), length, SNIPPET_STRIDE)
    probs = module.class_probabilities(adapted, snippets_of(frames, starts, length, device))
    # a demo with fewer steps than the meta-training episodes: the classes it does not show are no
    # answer; dropped, not renormalised (as MetaLocalizer.localize does), so mass on them counts
    # towards "none of the above" when the model has a none_threshold
    probs = probs[:, :n_labels]
    labels = np.asarray(torch.as_tensor(module.label(probs, method=method)).cpu())
    return starts, labels, probs.cpu().numpy()


def localize(cfg: LocalizeConfig) -> dict:
    """Run the command on a config; returns the summary (also written to ``out_dir/summary.json``)."""
    targets = [Path(t) for t in cfg.targets]
    if not targets:
        raise LocalizeError("targets: expected a non-empty list of video files, e.g. targets=[a.mp4,b.mp4]")
    target_boundaries = list(cfg.target_boundaries) if cfg.target_boundaries is not None else [None] * len(targets)
    if len(target_boundaries) != len(targets):
        raise LocalizeError(
            f"target_boundaries: expected one entry per target ({len(targets)}), got {len(target_boundaries)}"
        )
    device = _device(cfg.device)
    if cfg.decoding is not None and cfg.decoding not in DECODING_METHODS:
        raise LocalizeError(f"decoding: expected null or one of {DECODING_METHODS}, got {cfg.decoding!r}")
    module, length, size = load_localizer(cfg.ckpt_path, device)
    try:
        method = (cfg.decoding or stored_decoding(module, "smoothed=true (or name one with decoding=)")) if cfg.smoothed else "argmax"
    except LfoInputError as error:
        raise LocalizeError(str(error)) from None
    n_way = module.max_demo_steps  # None: any number of steps (nearest demo snippet)
    demo = prepare_demo(cfg, n_way, length, size)
    names = demo.names
    notes = _resize_notes(demo.video) + _unstored_choice_notes(module, method)
    if n_way is not None and len(names) < n_way:
        notes.append(f"the demo has {len(names)} steps, the checkpoint {n_way}-way episodes: "
                     f"only the demo's {len(names)} classes are predicted")
    # adapted once, then applied to every target
    adapted = module.adapt(snippets_of(demo.video.frames, demo.starts, length, device),
                           torch.as_tensor(demo.labels, device=device))

    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for path, stem, gt_path in zip(targets, _output_stems(targets), target_boundaries):
        video = read_video(path, size)
        notes += _resize_notes(video)
        n_frames = len(video.frames)
        if n_frames < length:
            raise LocalizeError(f"{path}: {n_frames} frames, fewer than one {length}-frame snippet")
        starts, labels, probs = label_target(module, adapted, video.frames, len(names), length, method, device)

        result = {"video": str(path), "n_frames": n_frames, "fps": video.fps, "n_snippets": int(len(starts))}
        gt_labels = None
        if gt_path is not None:
            gt_steps = read_boundaries(gt_path)
            check_within(gt_steps, video)
            unknown = sorted(set(gt_steps.names) - set(names))
            if unknown:
                notes.append(f"{gt_path}: labels {unknown} are not in the demo; scored as none of the above")
            # a snippet's ground truth is its middle frame's step (windows are not dropped here)
            _, gt_labels = snippet_windows(gt_steps.frame_labels(n_frames, names), length, SNIPPET_STRIDE, drop_mixed=False)
            result.update(accuracy=snippet_accuracy(labels, gt_labels), miou=snippet_miou(labels, gt_labels))

        files = {
            "snippets": out_dir / f"{stem}_snippets.csv",
            "segments": out_dir / f"{stem}_segments.json",
            "barcode": out_dir / f"{stem}_barcode.png",
        }
        runs.atomic_write_text(files["snippets"], _snippet_table(starts, length, labels, probs, names))
        segments = {"video": str(path), "n_frames": n_frames, "fps": video.fps, "labels": names,
                    "segments": merge_into_segments(labels, starts, length, names, video.fps)}
        runs.atomic_write_text(files["segments"], json.dumps(segments, indent=2) + "\n")
        figure = plots.barcode_figure(demo.labels, gt_labels, labels, label_names=names,
                                      title=f"{path.name} (demo {demo.video.path.name})")
        plots.save_figure(figure, files["barcode"])
        result["files"] = {k: str(v) for k, v in files.items()}
        results.append(result)

    summary = {
        "ckpt_path": str(cfg.ckpt_path),
        "algorithm": module.hparams.get("algorithm", "nearest_demo_snippet"),
        "demo": str(demo.video.path),
        "boundaries": str(demo.steps.path),
        "labels": names,
        "smoothed": bool(cfg.smoothed),
        "decoding": method,
        "switch_penalty": _switch_penalty(module) if method == "viterbi" else None,
        "snippet_length": length,
        "snippet_stride": SNIPPET_STRIDE,
        "notes": notes,
        "targets": results,
    }
    runs.atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def parse_args(argv: list[str]) -> LocalizeConfig:
    """``key=value`` arguments (Hydra's syntax, lists as ``[a,b]``) onto :class:`LocalizeConfig`."""
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(LocalizeConfig), OmegaConf.from_cli(argv))
        missing = sorted(OmegaConf.missing_keys(cfg))
        if missing:
            raise LocalizeError(f"missing required arguments: {', '.join(f'{k}=...' for k in missing)}")
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as error:
        raise LocalizeError(f"bad arguments: {error}".splitlines()[0]) from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__)
        return 0
    try:
        summary = localize(parse_args(argv))
    except (LocalizeError, FileNotFoundError) as error:
        print(f"lfo.localize: error: {error}", file=sys.stderr)
        return 2
    for note in summary["notes"]:
        print(f"note: {note}")
    for target in summary["targets"]:
        score = f", accuracy {target['accuracy']:.3f}, mIoU {target['miou']:.3f}" if "accuracy" in target else ""
        print(f"{target['video']}: {target['n_snippets']} snippets{score} -> {target['files']['segments']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
