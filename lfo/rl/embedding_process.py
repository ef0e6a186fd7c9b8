"""The side of :class:`lfo.rl.wrappers.EmbeddingWorker` that runs in its spawned process.

Kept apart, and light on imports (torch and numpy, plus what unpickling the reward and the renderer
loads), because a spawned process imports the module of every function it is sent: when this code
lived in :mod:`lfo.rl.wrappers`, each worker loaded stable-baselines3 and gymnasium before it could
embed its first chunk (docs/benchmarks.md, twenty-first session).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

# this process's copy of the reward (a LearnedReward), and the env that renders scenes (or None)
_REWARD: Any = None
_RENDERER: Any = None


def start(reward, threads: int, make_renderer: Callable[[], Any] | None) -> None:
    """The process's initializer: keep the reward, and build the renderer once."""
    global _REWARD, _RENDERER
    torch.set_num_threads(max(1, threads))
    _REWARD = reward
    _RENDERER = make_renderer() if make_renderer is not None else None


def embed(batch: np.ndarray) -> np.ndarray:
    """Embeddings of a chunk of frames, or of scenes rendered here first."""
    if _RENDERER is not None:
        batch = np.stack([_RENDERER.render_scene(scene) for scene in batch])
    return _REWARD.embed_frames(batch).numpy()
