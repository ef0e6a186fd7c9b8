"""Rollout videos of trained policies: what a PPO policy actually does, on disk and on the dashboard.

- :func:`record_episodes`: a policy (SB3 ``predict`` + its observation statistics, a
  :class:`~lfo.rl.chain.SubtaskPolicy`) run deterministically for a few episodes of a subtask env,
  every frame kept (the env's ``render()``, 64×64 by default);
- :func:`record_chained`: one whole-task trial of the chained subtask policies (:mod:`lfo.rl.chain`);
- :func:`write_rollouts`: per episode ``episode_<i>.mp4`` (opencv, ``mp4v``; re-opened and its
  frames counted before it is kept), ``episode_<i>.png`` (a filmstrip: a row of evenly spaced
  frames) and ``episode_<i>.gif``;
- :func:`log_rollouts`: the GIFs as ``wandb.Video`` and the filmstrips as images, to every
  ``WandbLogger`` among a trainer's loggers.

Why a GIF for wandb: ``wandb.Video`` encodes arrays with moviepy + imageio (not installed here,
``wandb[media]``), and browsers do not play the MPEG-4 Part 2 (``mp4v``) stream opencv writes (the
H.264 encoder is missing in opencv-python-headless). A GIF written with Pillow (a matplotlib
dependency) plays everywhere, and a file path needs no encoder in wandb.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

from lfo.rl.chain import SubtaskPolicy, chained_env, chained_trial

FPS = 20
MAX_STEPS = 150
FILMSTRIP_FRAMES = 8


@dataclass
class Rollout:
    frames: np.ndarray  # (T, H, W, 3) uint8: the frame after reset, then one after every step
    success: bool
    true_return: float = float("nan")  # the env's reward summed (NaN for a chained trial)
    paths: dict[str, Path] = field(default_factory=dict)  # "mp4", "png", "gif" once written

    @property
    def steps(self) -> int:
        return len(self.frames) - 1

    def video_array(self) -> np.ndarray:
        """``(T, C, H, W)`` uint8, the layout ``wandb.Video`` takes for arrays."""
        return np.ascontiguousarray(self.frames.transpose(0, 3, 1, 2))


# ---- recording -----------------------------------------------------------------------------------
def record_episodes(policy: SubtaskPolicy, make_env: Callable[[], gym.Env], n_episodes: int, seed: int,
                    max_steps: int = MAX_STEPS) -> list[Rollout]:
    """``n_episodes`` deterministic episodes (episode ``i`` reset with ``seed + i``), at most
    ``max_steps`` steps each (fewer when the env ends the episode first)."""
    if max_steps < 1:
        raise ValueError(f"record_episodes: max_steps must be >= 1, got {max_steps}")
    env = make_env()
    if env.render_mode != "rgb_array":
        env.close()
        raise ValueError(f"record_episodes needs an env with render_mode='rgb_array', got {env.render_mode!r}")
    rollouts = []
    try:
        for episode in range(n_episodes):
            obs, info = env.reset(seed=seed + episode)
            frames, total = [env.render()], 0.0
            for _ in range(max_steps):
                obs, reward, terminated, truncated, info = env.step(policy.act(obs))
                frames.append(env.render())
                total += float(reward)
                if terminated or truncated:
                    break
            rollouts.append(Rollout(np.stack(frames), bool(info.get("is_success", False)), total))
    finally:
        env.close()
    return rollouts


def record_chained(policies: Sequence[SubtaskPolicy], task: dict, seed: int,
                   max_steps_per_subtask: int = MAX_STEPS) -> Rollout:
    """One whole-task trial of the chained policies, exactly as :func:`lfo.rl.chain.run_chained`
    runs trial 0 of ``seed``, with every frame kept."""
    env = chained_env(policies, task, render=True)
    frames: list[np.ndarray] = []
    try:
        result = chained_trial(env, policies, seed, max_steps_per_subtask, frames=frames)
    finally:
        env.close()
    return Rollout(np.stack(frames), result["success"])


# ---- files ---------------------------------------------------------------------------------------
def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"expected frames of shape (T > 0, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    return frames


def _temporary(path: Path) -> Path:
    """A hidden name beside ``path`` that keeps its extension (opencv picks the container by it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.stem}.tmp{path.suffix}")


def count_video_frames(path: str | Path) -> int:
    """Frames opencv decodes from ``path`` (decoded, not the container's header count); -1 if it
    cannot open the file."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        return -1
    count = 0
    while capture.grab():
        count += 1
    capture.release()
    return count


def write_video(frames: np.ndarray, path: str | Path, fps: int = FPS) -> Path:
    """An mp4 (``mp4v``) of RGB ``frames``, kept only if it re-opens with all its frames."""
    frames, path = _check_frames(frames), Path(path)
    tmp = _temporary(path)
    try:
        height, width = frames.shape[1:3]
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
        if not writer.isOpened():
            raise RuntimeError(f"{path}: opencv cannot open an mp4v video writer")
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        decoded = count_video_frames(tmp)
        if decoded != len(frames):
            raise RuntimeError(f"{path}: wrote {len(frames)} frames but opencv reads back {decoded}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def filmstrip(frames: np.ndarray, n_frames: int = FILMSTRIP_FRAMES, gap: int = 2) -> np.ndarray:
    """``n_frames`` evenly spaced frames (the first and the last included) side by side, white gaps."""
    frames = _check_frames(frames)
    picked = frames[np.unique(np.linspace(0, len(frames) - 1, min(n_frames, len(frames))).round().astype(int))]
    height = frames.shape[1]
    separator = np.full((height, gap, 3), 255, np.uint8)
    columns = [part for frame in picked for part in (frame, separator)][:-1]
    return np.concatenate(columns, axis=1)


def write_filmstrip(frames: np.ndarray, path: str | Path, n_frames: int = FILMSTRIP_FRAMES) -> Path:
    path = Path(path)
    tmp = _temporary(path)
    try:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(filmstrip(frames, n_frames), cv2.COLOR_RGB2BGR)):
            raise RuntimeError(f"{path}: opencv could not write the PNG")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_gif(frames: np.ndarray, path: str | Path, fps: int = FPS) -> Path:
    from PIL import Image

    frames, path = _check_frames(frames), Path(path)
    images = [Image.fromarray(frame) for frame in frames]
    tmp = _temporary(path)
    try:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000 / fps), loop=0)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_rollouts(rollouts: Sequence[Rollout], directory: str | Path, fps: int = FPS,
                   name: str = "episode") -> list[Rollout]:
    """``<directory>/<name>_<i>.{mp4,png,gif}`` for each rollout; the paths go into ``rollout.paths``."""
    directory = Path(directory)
    for i, rollout in enumerate(rollouts):
        stem = directory / f"{name}_{i}"
        rollout.paths = {
            "mp4": write_video(rollout.frames, stem.with_suffix(".mp4"), fps),
            "png": write_filmstrip(rollout.frames, stem.with_suffix(".png")),
            "gif": write_gif(rollout.frames, stem.with_suffix(".gif"), fps),
        }
    return list(rollouts)


# ---- loggers -------------------------------------------------------------------------------------
def log_rollouts(loggers, key: str, rollouts: Sequence[Rollout], step: int | None = None) -> int:
    """The written rollouts to every ``WandbLogger`` in ``loggers``: GIFs under ``<key>/videos``,
    filmstrips under ``<key>/filmstrips``. Returns how many loggers took them (CSV: none; the
    files beside the run are the record)."""
    from lightning.pytorch.loggers import WandbLogger

    wandb_loggers = [logger for logger in loggers if isinstance(logger, WandbLogger)]
    if not wandb_loggers or not rollouts:
        return 0
    missing = [i for i, r in enumerate(rollouts) if not {"gif", "png"} <= set(r.paths)]
    if missing:
        raise ValueError(f"log_rollouts: rollouts {missing} have no files yet; call write_rollouts first")
    captions = [f"{'success' if r.success else 'failure'}, {r.steps} steps" for r in rollouts]
    for logger in wandb_loggers:
        logger.log_video(key=f"{key}/videos", videos=[str(r.paths["gif"]) for r in rollouts], step=step,
                         caption=captions)
        logger.log_image(key=f"{key}/filmstrips", images=[str(r.paths["png"]) for r in rollouts], step=step,
                         caption=captions)
    return len(wandb_loggers)
