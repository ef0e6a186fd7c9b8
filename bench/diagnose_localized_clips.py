"""How clean are the clips a localizer finds for reward learning? (ground truth used only to measure)

For every video of the reward-learning task (data=reward_clips: preset A, seed 1) except the demo,
the localizer checkpoint is adapted on the demo and labels the snippets with each decoding; the
clips are cut exactly as ``data.clip_source=localizer`` cuts them (``localize_videos``,
``clips.localized_clips``, ``clips.drop_short``; ``clips.most_confident`` for the keep fraction). Per decoding,
boundary snap window and boundary trim:

- purity: the share of a clip's frames whose true step is the clip's step (mean over clips), and the
  share of clips less than half pure (a clip of the wrong step);
- end purity: the same over each clip's last 10 frames, which a time-ordering reward learns as
  the goal; and the share of clips whose last 10 frames are mostly another step's;
- purity of the clips of the most confident share of the videos (``data.localizer_keep_fraction``);
- the fingertip's distance to the step's target at the clip's last frame (the goal g learns):
  median, and the share of clips farther than the env's completion radius.

    .venv/bin/python bench/diagnose_localized_clips.py --ckpt CKPT --data-dir data --json OUT.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from lfo.data import clips as C
from lfo.data.reward_datamodule import RewardClipDataModule, localize_videos
from lfo.rl.ppo import observations_from_states

END_FRAMES = 10
COMPLETION_RADIUS = 0.05  # MultiReacherEnv's default


def clip_purity(true_steps: np.ndarray, clip: C.Clip) -> tuple[float, float]:
    frames = true_steps[clip.start : clip.end] == clip.subtask
    return float(frames.mean()), float(frames[-END_FRAMES:].mean())


def end_distance(video, clip: C.Clip, subtask_colors) -> float:
    """Fingertip to the clip's step's target at its last frame (the policy observation's offset)."""
    target = list(video.colors).index(subtask_colors[clip.subtask])
    observation = observations_from_states(video.states[clip.end - 1 : clip.end], target, len(video.actions[0]))
    return float(np.linalg.norm(observation[0, 2:4]))


def measure(videos, targets, localized, subtask_colors, trim: int, snap: int, min_length: int) -> dict:
    purities, ends, distances, per_video = [], [], [], []
    for v, found in zip(targets, localized):
        video = videos[v]
        true_steps = np.full(len(video.frames), -1)
        for k, color in enumerate(subtask_colors):
            true_steps[np.asarray(video.labels) == color] = k
        clips = C.drop_short(C.localized_clips(v, found.labels, len(video.frames), len(subtask_colors), trim,
                                               snap, video.frames), min_length)
        scores = [clip_purity(true_steps, c) for c in clips]
        purities += [s[0] for s in scores]
        ends += [s[1] for s in scores]
        distances += [end_distance(video, c, subtask_colors) for c in clips]
        per_video.append((found.confidence, [s[0] for s in scores]))
    purities, ends, distances = np.array(purities), np.array(ends), np.array(distances)
    by_confidence = {}
    for keep in (0.25, 0.5, 1.0):
        kept = [p for i in C.most_confident([c for c, _ in per_video], keep) for p in per_video[i][1]]
        by_confidence[str(keep)] = round(float(np.mean(kept)), 4)
    return {
        "clips": int(len(purities)),
        "purity": round(float(purities.mean()), 4),
        "share_wrong_step": round(float((purities < 0.5).mean()), 4),
        "end_purity": round(float(ends.mean()), 4),
        "share_end_mostly_wrong": round(float((ends < 0.5).mean()), 4),
        "end_distance_median": round(float(np.median(distances)), 4),
        "share_end_outside_completion_radius": round(float((distances > COMPLETION_RADIUS).mean()), 4),
        "purity_by_keep_fraction": by_confidence,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a MetaLocalizer checkpoint for 2-step tasks, or a classifier checkpoint")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--decodings", default="argmax,model,segments")
    parser.add_argument("--trims", default="0,16,24,32")
    parser.add_argument("--snaps", default="0", help="boundary snap windows (data.localizer_boundary_snap)")
    parser.add_argument("--task", default="0,1", help="colour ids of the reward task (data.task)")
    parser.add_argument("--min-clip-length", type=int, default=C.DEFAULT_MIN_CLIP_LENGTH)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    start = time.perf_counter()
    data = RewardClipDataModule(data_dir=args.data_dir, dataset={"preset": "A", "seed": 1, "unseen_videos_per_task": 0},
                                task=[int(c) for c in args.task.split(",")], clip_source="gt", seed=0)
    data.setup("fit")
    videos, colors = data.videos, data.task_info["subtask_colors"]
    targets = [v for v in range(len(videos)) if v != data.hparams.demo_index]
    results = {}
    for decoding in args.decodings.split(","):
        localized = localize_videos(args.ckpt, videos[data.hparams.demo_index], [videos[v] for v in targets],
                                    colors, decoding=decoding)
        for snap in (int(w) for w in args.snaps.split(",")):
            for trim in (int(t) for t in args.trims.split(",")):
                row = measure(videos, targets, localized, colors, trim, snap, args.min_clip_length)
                name = f"{decoding}/trim_{trim}" if not snap else f"{decoding}/snap_{snap}/trim_{trim}"
                results[name] = row
                print(f"{decoding:>9} snap {snap:>2} trim {trim:>2}: {row}", flush=True)
    payload = {"ckpt": args.ckpt, "videos": len(targets), "results": results,
               "wall_s": round(time.perf_counter() - start, 1)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=2)


if __name__ == "__main__":
    main()
