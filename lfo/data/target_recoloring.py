"""Target recolouring (beyond the paper): meta-training episodes whose targets wear new colours.

Panel A trains on four colours, at hues 40°, 60°, 200° and 240°: red is always 1 - blue, and its one
close pair (40° / 60°) differs in green alone. Its unseen tasks between two greens (80°, 100°,
140°: red or blue at a middle value, green at 1) stay at chance. A transform of the whole frame
(hue rotation, channel order, colour mixing) moves every target together and keeps the four
colours' relations, so training never shows such a pair (docs/results.md, Table I panel A,
thirteenth session). Here each target colour of an episode gets a hue of its own, drawn at
random, and both videos are rendered again from their stored states.

- No hue within ``margin`` degrees (10°, half the palette's step) of a held-out colour is drawn:
  the colours of the test splits and of ``data.unseen_val_colors``. Those splits still show
  colours that training never showed.
- The drawn hues lie at least ``min_separation`` degrees (20°, the palette's step) apart, so that
  no two targets look alike.
- ``close_goals`` (0: never) is the fraction of recoloured episodes whose first two goal colours
  (the demo's first two steps) lie ``min_separation`` to ``min_separation + close_width`` degrees
  apart (20° to 30°). Panel A's hardest tasks on both test rows are its 20° goal pairs (40° / 60°
  seen, 80° / 100° unseen), and a uniform draw gives a goal pair under 30° in 5–6 % of the episodes.
- Each colour keeps its saturation and value; only the hue changes, unless ``min_saturation`` is
  below 1: then each colour's saturation is its own times U(``min_saturation``, 1). Full hues
  outside panel A's held-out windows keep red within 1/6 of 0 or 1 wherever green is 1 (the
  60-120° sector holds the held-out 80° and 100°), so training never shows the middle red levels
  that tell the unseen 80° (.67, 1, 0) from 100° (.33, 1, 0); paler colours have them (120° at
  saturation .6 is (.4, 1, .4)). A paler colour may lie nearer a held-out one in RGB than its hue
  says, so each drawn colour also keeps the RGB distance of ``margin`` at full saturation
  (10°: 1/6) from every held-out colour and from the episode's other colours, else it keeps its
  own saturation.
- The same new colours serve both videos of the episode (demo and target), so that the demo's
  steps still name the target's.

``render_scene`` gives the pixels ``render`` gave (tested). The stored angles are float32, which
moves a pixel now and then.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from lfo.data.episodes import SnippetVideo
from lfo.envs.colors import color_hue, color_rgb

# tries of a draw of well-separated hues before giving up (the constructor checks that one can exist)
_MAX_DRAWS = 1000


@dataclass(frozen=True)
class VideoScene:
    """What is needed to render one stored video again: the arm's joint angles at each frame, the
    targets' positions (fixed during a video) and their colour ids."""

    angles: np.ndarray  # (T, n_joints)
    target_positions: np.ndarray  # (n_targets, 2)
    color_ids: tuple[int, ...]  # (n_targets,)

    @classmethod
    def from_states(cls, states: np.ndarray, color_ids: Sequence[int], n_joints: int) -> "VideoScene":
        """From a stored video's ``states`` (``MultiReacherEnv.get_state`` at each frame: angles,
        velocities, fingertip x, y, then each target's x, y) and its targets' colour ids."""
        states = np.asarray(states)
        n_targets = len(color_ids)
        expected = 2 * n_joints + 2 + 2 * n_targets
        if states.ndim != 2 or states.shape[1] != expected:
            raise ValueError(f"video states: expected (T, {expected}) for {n_joints} joints and {n_targets} targets, "
                             f"got {states.shape}")
        positions = states[0, 2 * n_joints + 2:].reshape(n_targets, 2)
        return cls(states[:, :n_joints].astype(np.float64), positions.astype(np.float64),
                   tuple(int(c) for c in color_ids))


def _hue_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Circular distance between hues in degrees."""
    d = np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)) % 360.0
    return np.minimum(d, 360.0 - d)


class TargetRecoloring:
    """Draws new target colours for an episode and renders its videos with them.

    Args:
        scenes: one :class:`VideoScene` per sequence of the episode dataset, in its order.
        held_out_color_ids: colours of the test and validation splits; no hue within ``margin`` of
            theirs is drawn.
        probability: the fraction of episodes recoloured (the others keep the stored frames).
        max_colors: the most distinct colours an episode's two videos show (checked at once to be
            drawable).
        close_goals: the fraction of recoloured episodes whose first two goal colours (the demo's
            first two steps) are drawn ``min_separation`` to ``min_separation + close_width`` apart.
        min_saturation: in (0, 1]; below 1, each drawn colour's saturation is its own times
            U(min_saturation, 1) (1: each colour keeps its own).
        env_kwargs: ``MultiReacherEnv`` arguments of the stored videos (``n_targets``, ``n_joints``,
            ``image_size``); the renderer is made on first use, in the process that uses it.
    """

    def __init__(self, scenes: Sequence[VideoScene], held_out_color_ids: Sequence[int], probability: float,
                 env_kwargs: dict[str, Any], max_colors: int, margin: float = 10.0, min_separation: float = 20.0,
                 close_goals: float = 0.0, close_width: float = 10.0, min_saturation: float = 1.0):
        if not 0.0 < probability <= 1.0:
            raise ValueError(f"target recolouring (data.recolor_targets): expected a probability in (0, 1], got {probability!r}")
        if not 0.0 <= close_goals <= 1.0:
            raise ValueError(f"target recolouring (data.recolor_close_goals): expected a fraction in [0, 1], got {close_goals!r}")
        if not 0.0 < min_saturation <= 1.0:
            raise ValueError(f"target recolouring (data.recolor_min_saturation): expected a number in (0, 1] (1: off), "
                             f"got {min_saturation!r}")
        self.scenes = list(scenes)
        self.min_saturation = float(min_saturation)
        self.held_out_rgb = np.array([color_rgb(c) for c in sorted(set(int(c) for c in held_out_color_ids))],
                                     dtype=float).reshape(-1, 3)
        self.held_out_hues = np.array(sorted({round(color_hue(c), 6) for c in held_out_color_ids}), dtype=float)
        self.probability = float(probability)
        self.env_kwargs = dict(env_kwargs)
        self.margin, self.min_separation = float(margin), float(min_separation)
        self.close_goals, self.close_width = float(close_goals), float(close_width)
        self.allowed_hues = self._allowed_grid()
        # the RGB distance of two full colours ``margin`` apart in hue
        self.margin_rgb = float(np.linalg.norm(np.subtract(colorsys.hsv_to_rgb(0.0, 1.0, 1.0),
                                                           colorsys.hsv_to_rgb(self.margin / 360.0, 1.0, 1.0))))
        self._env = None
        # fail now, not in a DataLoader worker, if one try of an episode's draw fails (seeded, so the
        # same every run)
        held = f"the held-out hues {self.held_out_hues.round(0).tolist()} (margin {self.margin:g}°)"
        try:
            self.draw_hues(np.random.default_rng(0), max_colors)
        except RuntimeError:
            raise ValueError(
                f"target recolouring (data.recolor_targets): {max_colors} hues {self.min_separation:g}° apart are (nearly) never drawn away "
                f"from {held}") from None
        if self.close_goals > 0 and max_colors >= 2:
            if not self.close_width > 0:
                raise ValueError(f"target recolouring (data.recolor_close_goals): expected a close_width above 0°, got {close_width!r}")
            try:
                self.draw_hues(np.random.default_rng(0), max_colors, close_pair=True)
            except RuntimeError:
                raise ValueError(
                    f"target recolouring (data.recolor_close_goals): {max_colors} hues {self.min_separation:g}° apart, two of them "
                    f"within {self.min_separation + self.close_width:g}°, are (nearly) never drawn away from {held}") from None

    def _allowed_grid(self) -> np.ndarray:
        """Hues at 0.1° steps farther than ``margin`` from every held-out hue."""
        grid = np.round(np.arange(3600) * 0.1, 1)
        if len(self.held_out_hues) == 0:
            return grid
        nearest = _hue_distance(grid[:, None], self.held_out_hues[None, :]).min(axis=1)
        return grid[nearest > self.margin + 1e-6]

    @property
    def allowed_fraction(self) -> float:
        return len(self.allowed_hues) / 3600.0

    def draw_hues(self, rng: np.random.Generator, n: int, close_pair: bool = False) -> np.ndarray:
        """``n`` allowed hues (degrees, on a 0.1° grid), each pair at least ``min_separation`` apart:
        one at a time among the allowed hues still far enough from those drawn, again from the start
        when none is left. ``close_pair``: the second hue also lies within ``min_separation +
        close_width`` of the first."""
        for _ in range(_MAX_DRAWS):
            hues, candidates = [], self.allowed_hues
            while len(hues) < n and len(candidates):
                choices = candidates
                if close_pair and len(hues) == 1:
                    choices = candidates[_hue_distance(candidates, hues[0]) <= self.min_separation + self.close_width]
                    if not len(choices):
                        break
                hue = float(rng.choice(choices))
                hues.append(hue)
                candidates = candidates[_hue_distance(candidates, hue) >= self.min_separation]
            if len(hues) == n:
                return np.array(hues)
        raise RuntimeError(f"target recolouring (data.recolor_targets): no {n} hues {self.min_separation:g}° apart in {_MAX_DRAWS} draws")

    def new_colors(self, rng: np.random.Generator, color_ids: Sequence[int],
                   close_ids: Sequence[int] = ()) -> dict[int, tuple[float, float, float]]:
        """A new RGB colour for each distinct colour id: a drawn hue at the colour's own value and
        saturation (times a drawn factor when ``min_saturation`` < 1). Two ``close_ids`` (colours
        among ``color_ids``) get a close pair of hues."""
        distinct = set(int(c) for c in color_ids)
        close = sorted(set(int(c) for c in close_ids))
        if close and len(close) != 2:
            raise ValueError(f"target recolouring: a close pair is two colour ids, got {close}")
        if set(close) - distinct:
            raise ValueError(f"target recolouring: the close pair {close} is not among the colours {sorted(distinct)}")
        ids = close + sorted(distinct - set(close))
        hues = self.draw_hues(rng, len(ids), close_pair=bool(close))
        colors: dict[int, tuple[float, float, float]] = {}
        for color_id, hue in zip(ids, hues):
            _, saturation, value = colorsys.rgb_to_hsv(*color_rgb(color_id))
            # drawn only when asked for, so that runs without it keep their streams
            colors[color_id] = (self._paler(rng, hue, saturation, value, colors) if self.min_saturation < 1.0
                                else colorsys.hsv_to_rgb(hue / 360.0, saturation, value))
        return colors

    def _paler(self, rng: np.random.Generator, hue: float, saturation: float, value: float,
               drawn: dict[int, tuple[float, float, float]], tries: int = 20) -> tuple[float, float, float]:
        """``hue`` at a drawn lower saturation, at least ``margin_rgb`` from every held-out colour and
        every colour already ``drawn``; at its own ``saturation`` when no try is."""
        others = np.concatenate([self.held_out_rgb, np.array(list(drawn.values()), dtype=float).reshape(-1, 3)])
        for _ in range(tries):
            rgb = colorsys.hsv_to_rgb(hue / 360.0, saturation * rng.uniform(self.min_saturation, 1.0), value)
            if not len(others) or np.linalg.norm(others - np.array(rgb), axis=1).min() >= self.margin_rgb - 1e-9:
                return rgb
        return colorsys.hsv_to_rgb(hue / 360.0, saturation, value)

    def render(self, scene: VideoScene, colors: dict[int, tuple[float, float, float]]) -> np.ndarray:
        """The video of ``scene`` with its targets in ``colors`` (colour id -> RGB), (T, H, W, 3) uint8."""
        if self._env is None:
            from lfo.envs.reacher import MultiReacherEnv

            self._env = MultiReacherEnv(**self.env_kwargs, render_mode="rgb_array")
            self._env.reset(seed=0)
        rgb = np.array([colors[c] for c in scene.color_ids], dtype=np.float64).ravel()
        fixed = np.concatenate([scene.target_positions.ravel(), rgb])
        return np.stack([self._env.render_scene(np.concatenate([angles, fixed])) for angles in scene.angles])

    def __call__(self, rng: np.random.Generator, videos: Sequence[SnippetVideo],
                 indices: Sequence[int]) -> list[SnippetVideo]:
        """The episode's ``videos`` (the dataset's sequences at ``indices``), recoloured together
        with probability ``probability``; otherwise as they are."""
        if rng.random() >= self.probability:
            return list(videos)
        for video, index in zip(videos, indices):
            if not isinstance(video, SnippetVideo) or len(video.frames) != len(self.scenes[index].angles):
                raise ValueError(f"target recolouring: sequence {index} is not the stored video its scene was read from")
        ids = [c for index in indices for c in self.scenes[index].color_ids]
        close_ids: list[int] = []
        # drawn only when asked for, so that runs without it keep their streams
        if self.close_goals > 0 and rng.random() < self.close_goals:
            # the demo's first two steps (tasks of three goals reach them in a random order per video)
            labels = np.asarray(videos[0].labels)
            reached = labels[np.sort(np.unique(labels, return_index=True)[1])]
            shown = set(ids)
            goals = [int(c) for c in reached if int(c) in shown]
            close_ids = goals[:2] if len(goals) >= 2 else []
        colors = self.new_colors(rng, ids, close_ids)
        return [replace(video, frames=self.render(self.scenes[index], colors)) for video, index in zip(videos, indices)]

    def __getstate__(self) -> dict:
        # DataLoader workers make their own renderer (a pybullet client does not pickle)
        state = dict(self.__dict__)
        state["_env"] = None
        return state

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
