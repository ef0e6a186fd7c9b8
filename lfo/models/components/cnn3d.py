"""The paper's 3D CNN snippet classifier (REFERENCE §3).

Input ``(N, 3, 16, 64, 64)`` snippets, float in [0, 1] or uint8 frames (scaled here); three Conv3d + BatchNorm + ReLU blocks, an FC
layer to the 256-d feature space, and a linear head to ``n_way`` logits. The N snippets are
independent (only BatchNorm's batch statistics couple them).

Widths (``channels``, beyond the paper): the blocks' output channels, the original's 8, 16, 16 by
default. The first block, on the 64 x 64 input, dominates the cost: one training step of a batch
of 32 on one core takes about 1.2x as long with 16, 32, 16 and 2.3x with 32, 32, 16
(bench/bench_cnn3d_widths.py, docs/benchmarks.md).

Paddings: the original is TensorFlow with "SAME" padding; here each conv pads half its kernel,
``(3, 3, 3)`` for k7 and ``(1, 1, 1)`` for k3, which gives the same output sizes:
time 16 -> 16 -> 16 -> 16 (stride 1), space 64 -> 16 -> 4 -> 2 (strides 4, 4, 2), so the last
block has 16 x 16 x 2 x 2 = 1024 features for the FC layer. (TF pads asymmetrically where the
padding is odd; the one-pixel offset is immaterial.)

Normalisation (``norm``): ``"batch"`` (the default, the original's) is BatchNorm with the
statistics of the current batch in training *and* evaluation (``track_running_stats=False``):
a demo or target video is then normalised by its own snippets, which removes what all its
snippets share, while training batches mix many videos (docs/diagnosis_localization.md).
``"running"`` is BatchNorm with running statistics in eval mode; ``"group"`` (4 groups) and
``"instance"`` (one group per channel) are GroupNorm, which normalises each snippet alone, so
features no longer depend on what else is in the batch.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

SNIPPET_SHAPE = (3, 16, 64, 64)
ORIGINAL_CHANNELS = (8, 16, 16)
NORMS = ("batch", "running", "group", "instance")


def _norm_layer(norm: str, channels: int) -> nn.Module:
    if norm == "batch":
        return nn.BatchNorm3d(channels, track_running_stats=False)
    if norm == "running":
        return nn.BatchNorm3d(channels)
    if norm == "group":
        return nn.GroupNorm(4, channels)
    if norm == "instance":
        return nn.GroupNorm(channels, channels)
    raise ValueError(f"model.net.norm: expected one of {NORMS}, got {norm!r}")


def _conv_block(c_in: int, c_out: int, kernel: int, spatial_stride: int, norm: str) -> list[nn.Module]:
    return [
        nn.Conv3d(c_in, c_out, kernel, stride=(1, spatial_stride, spatial_stride), padding=kernel // 2),
        _norm_layer(norm, c_out),
        nn.ReLU(),
    ]


class Cnn3dBackbone(nn.Sequential):
    """Snippets ``(N, 3, 16, 64, 64)`` -> features ``(N, feature_dim)``."""

    def __init__(
        self, in_channels: int = 3, feature_dim: int = 256, norm: str = "batch", channels: Sequence[int] = ORIGINAL_CHANNELS
    ):
        channels = tuple(channels)
        if len(channels) != 3 or any(not isinstance(c, int) or c < 1 for c in channels):
            raise ValueError(
                f"model.net.channels: expected 3 positive integers (the original: {list(ORIGINAL_CHANNELS)}), "
                f"got {list(channels)}"
            )
        c1, c2, c3 = channels
        super().__init__(
            *_conv_block(in_channels, c1, 7, 4, norm),
            *_conv_block(c1, c2, 7, 4, norm),
            *_conv_block(c2, c3, 3, 2, norm),
            nn.Flatten(),
            nn.Linear(c3 * 16 * 2 * 2, feature_dim),
            nn.ReLU(),
        )
        self.in_channels = in_channels
        self.out_dim = feature_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        expected = (self.in_channels, *SNIPPET_SHAPE[1:])
        if x.dim() != 5 or tuple(x.shape[1:]) != expected:
            raise ValueError(f"cnn3d: expected snippets (N, {', '.join(map(str, expected))}), got {tuple(x.shape)}")
        if x.dtype == torch.uint8:
            # batches stay uint8 frames until here: 4x less to copy, collate and move to a GPU
            x = x.float().div_(255.0)
        return super().forward(x)


class Cnn3d(nn.Module):
    """``backbone`` (-> 256-d features) and ``head`` (``nn.Linear`` -> ``n_way`` logits)."""

    def __init__(
        self,
        n_way: int,
        in_channels: int = 3,
        feature_dim: int = 256,
        init_std: float = 0.02,
        norm: str = "batch",
        channels: Sequence[int] = ORIGINAL_CHANNELS,
    ):
        super().__init__()
        if n_way < 1:
            raise ValueError(f"cnn3d: n_way must be >= 1, got {n_way}")
        self.backbone = Cnn3dBackbone(in_channels, feature_dim, norm, channels)
        self.head = nn.Linear(feature_dim, n_way)
        for module in self.modules():
            if isinstance(module, (nn.Conv3d, nn.Linear)):
                nn.init.normal_(module.weight, std=init_std)
                nn.init.zeros_(module.bias)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x))
