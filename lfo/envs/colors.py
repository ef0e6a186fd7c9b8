"""The reacher's colour palette: colour ids -> RGB.

A *colour id* is an index into :data:`PALETTE`; datasets store colour ids, never RGB.

- ids 0..17: the original implementation's colours (REFERENCE §2): the 18 HSV hues
  0°, 20°, ..., 340° at S = V = 1, shuffled with a fixed seed. ids [0:4] are the
  meta-training colours of presets A/B, ids [4:8] the unseen-task colours.
- ids 18..71: the same 18 hues (same shuffled order) at three further (S, V) levels, so that
  preset C has 36 + 36 distinct colours: ids 18..35 at (S, V) = (1.0, 0.55) (dark),
  ids 36..53 at (0.45, 1.0) (pastel), ids 54..71 at (0.6, 0.75) (muted).
  Preset C trains on ids [0:36] (full + dark) and tests unseen tasks on ids [36:72]
  (pastel + muted): new hue/saturation combinations, not just new hues.
"""

import colorsys

import numpy as np

N_HUES = 18
PALETTE_SEED = 0
# (saturation, value) of each block of 18 hues, in id order.
SATURATION_VALUE_LEVELS = ((1.0, 1.0), (1.0, 0.55), (0.45, 1.0), (0.6, 0.75))


def _build_palette() -> np.ndarray:
    hues_deg = np.arange(N_HUES) * (360 // N_HUES)
    hue_order = np.random.default_rng(PALETTE_SEED).permutation(N_HUES)
    rgb = [
        colorsys.hsv_to_rgb(hues_deg[h] / 360.0, saturation, value)
        for saturation, value in SATURATION_VALUE_LEVELS
        for h in hue_order
    ]
    return np.asarray(rgb, dtype=np.float64)


PALETTE: np.ndarray = _build_palette()  # (72, 3) RGB in [0, 1]
N_COLORS = len(PALETTE)
META_TRAIN_COLORS = tuple(range(0, 4))
UNSEEN_COLORS = tuple(range(4, 8))


def color_hue(color_id: int) -> float:
    """A colour id's hue in degrees [0, 360)."""
    return 360.0 * colorsys.rgb_to_hsv(*color_rgb(color_id))[0]


def color_rgb(color_id: int) -> tuple[float, float, float]:
    """RGB triple in [0, 1] of a colour id."""
    if not 0 <= int(color_id) < N_COLORS:
        raise ValueError(f"colour id {color_id} outside the palette (expected 0..{N_COLORS - 1})")
    return tuple(float(c) for c in PALETTE[int(color_id)])
