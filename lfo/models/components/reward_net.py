"""The time-ordering network g of REFERENCE §4 and the reward built from it.

g(o, o') is a logit for "o comes before o' in the same activity". Trained on frame pairs of one
subtask's clips, g(o_0, o_t) grows with the progress of that subtask, so the paper's reward is

    R_t = g(o_0, o_{t+1}) - g(o_0, o_t),      o_0 = the episode's first frame.

Frames enter as ``(..., H, W, 3)`` uint8 (what ``env.render()`` and the video store give) or as
``(..., 3, H, W)`` floats in [0, 1]; :func:`frames_to_input` converts on the network's device.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

EMBED_DIM = 32


def frames_to_input(frames: np.ndarray | torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """``(..., H, W, 3)`` uint8 frames -> ``(..., 3, H, W)`` float32 in [0, 1] on ``device``.

    Float tensors are taken to be channel-first in [0, 1] already and only moved."""
    frames = torch.as_tensor(frames)
    if frames.dtype == torch.uint8:
        if frames.shape[-1] != 3:
            raise ValueError(f"uint8 frames must be (..., H, W, 3), got shape {tuple(frames.shape)}")
        # move the small uint8 array first, convert on the device
        return frames.to(device, non_blocking=True).movedim(-1, -3).float().div_(255.0)
    if frames.shape[-3] != 3:
        raise ValueError(f"float frames must be (..., 3, H, W), got shape {tuple(frames.shape)}")
    return frames.to(device, dtype=torch.float32)


def _conv_bn_relu(c_in: int, c_out: int, kernel: int, stride: int) -> nn.Sequential:
    # "same" padding as in the original (TensorFlow) network: 64 -> 16 -> 4 -> 2
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class FrameEmbedder(nn.Module):
    """One frame -> a 32-d embedding: conv 3->8 k7 s4, 8->16 k7 s4, 16->16 k3 s2, FC 64->32, FC 32->32."""

    def __init__(self, image_size: int = 64, embed_dim: int = EMBED_DIM):
        super().__init__()
        self.convs = nn.Sequential(
            _conv_bn_relu(3, 8, 7, 4),
            _conv_bn_relu(8, 16, 7, 4),
            _conv_bn_relu(16, 16, 3, 2),
        )
        with torch.no_grad():
            flat = self.convs(torch.zeros(2, 3, image_size, image_size)).flatten(1).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, 32), nn.ReLU(inplace=True), nn.Linear(32, embed_dim))
        self.embed_dim = embed_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(x).flatten(1))


class KeypointEmbedder(nn.Module):
    """One frame -> an embedding through ``keypoints`` expected image positions (beyond the paper).

    The paper's first conv (3->8 k7 s4), conv 8->16 k3 (BN, ReLU), conv 16->K k3, all on a 16x16
    grid; a spatial softmax turns each of the K maps into the expected (x, y) of its activation,
    in [-1, 1]; FC 2K->32 ReLU, FC 32->embed_dim.
    Why: the paper's embedder ends on a 2x2 grid, and one policy step moves the fingertip under a
    third of a pixel (docs/results.md); an expected position moves continuously with what it tracks,
    so a sub-pixel step still changes the embedding, and g can place its peak on the target.
    """

    def __init__(self, image_size: int = 64, embed_dim: int = EMBED_DIM, keypoints: int = 16):
        super().__init__()
        self.convs = nn.Sequential(
            _conv_bn_relu(3, 8, 7, 4),
            _conv_bn_relu(8, 16, 3, 1),
            nn.Conv2d(16, keypoints, 3, padding=1),
        )
        with torch.no_grad():
            height, width = self.convs(torch.zeros(2, 3, image_size, image_size)).shape[-2:]
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], dim=-1), persistent=False)
        # the softmax's learned sharpness (an inverse temperature), on a log scale; starts at 1
        self.log_sharpness = nn.Parameter(torch.zeros(()))
        self.fc = nn.Sequential(nn.Linear(2 * keypoints, 32), nn.ReLU(inplace=True), nn.Linear(32, embed_dim))
        self.embed_dim = embed_dim

    def positions(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` frames -> ``(N, K, 2)``: each map's expected (x, y) under its softmax."""
        return expected_positions(self.convs(x) * self.log_sharpness.exp(), self.grid)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.positions(x).flatten(1))


def expected_positions(maps: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``(N, K, h, w)`` maps -> ``(N, K, 2)``: the expected grid position under each map's softmax."""
    return torch.softmax(maps.flatten(2), dim=-1) @ grid


EMBEDDERS = {"paper": FrameEmbedder, "keypoints": KeypointEmbedder}


def _folded_conv(conv: nn.Conv2d, norm: nn.BatchNorm2d | None, scale: torch.Tensor | float = 1.0):
    """``scale * norm(conv(x))`` (BatchNorm with its running statistics) as one conv's weight and bias."""
    bias = conv.bias if conv.bias is not None else torch.zeros(conv.out_channels)
    weight, shift = conv.weight, bias
    if norm is not None:
        factor = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        weight, shift = weight * factor[:, None, None, None], (bias - norm.running_mean) * factor + norm.bias
    return (weight * scale).detach().clone(), (shift * scale).detach().clone()


class InferenceEmbedder(nn.Module):
    """A frozen :class:`FrameEmbedder` or :class:`KeypointEmbedder` for inference: each BatchNorm
    (running statistics) folded into its conv, the keypoint softmax's sharpness into the last conv,
    and a functional forward. Same outputs, less work per frame (docs/benchmarks.md). The folded
    weights are non-persistent buffers, so ``.to(device)`` moves them."""

    def __init__(self, embedder: FrameEmbedder | KeypointEmbedder):
        super().__init__()
        self.conv_shapes = []  # per conv: stride, padding, and whether a ReLU follows
        layers = list(embedder.convs)
        for i, layer in enumerate(layers):
            conv, norm = (layer[0], layer[1]) if isinstance(layer, nn.Sequential) else (layer, None)
            last_of_keypoints = isinstance(embedder, KeypointEmbedder) and i == len(layers) - 1
            scale = embedder.log_sharpness.exp() if last_of_keypoints else 1.0
            weight, bias = _folded_conv(conv, norm, scale)
            self.register_buffer(f"conv{i}_weight", weight, persistent=False)
            self.register_buffer(f"conv{i}_bias", bias, persistent=False)
            self.conv_shapes.append((conv.stride, conv.padding, isinstance(layer, nn.Sequential)))
        self.register_buffer("grid", embedder.grid.clone() if isinstance(embedder, KeypointEmbedder) else None,
                             persistent=False)
        for i, linear in enumerate(m for m in embedder.fc if isinstance(m, nn.Linear)):
            self.register_buffer(f"fc{i}_weight", linear.weight.detach().clone(), persistent=False)
            self.register_buffer(f"fc{i}_bias", linear.bias.detach().clone(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (stride, padding, relu) in enumerate(self.conv_shapes):
            x = F.conv2d(x, getattr(self, f"conv{i}_weight"), getattr(self, f"conv{i}_bias"), stride, padding)
            if relu:
                x = F.relu_(x)
        features = expected_positions(x, self.grid) if self.grid is not None else x
        x = F.relu_(F.linear(features.flatten(1), self.fc0_weight, self.fc0_bias))
        return F.linear(x, self.fc1_weight, self.fc1_bias)


class TimeOrderNet(nn.Module):
    """g: a logit for "the first frame comes before the second", from the two frames' embeddings.

    ``order_head`` says how the two embeddings meet:
    - ``concat`` (the paper): concatenated (64) -> FC 64->32 ReLU -> FC 32->1;
    - ``difference`` (beyond the paper): one progress score per frame, h = FC 32->32 ReLU -> FC 32->1,
      and g(o, o') = h(o') - h(o). g is then antisymmetric by construction, and the reward
      R_t = h(o_{t+1}) - h(o_t) is the step of a potential of the current frame alone, whatever the
      episode's first frame (which, for a later subtask, the demos never show from a random pose).
    """

    ORDER_HEADS = ("concat", "difference")

    def __init__(self, image_size: int = 64, embed_dim: int = EMBED_DIM, hidden_dim: int = 32,
                 order_head: str = "concat", embedder: str = "paper"):
        super().__init__()
        if order_head not in self.ORDER_HEADS:
            raise ValueError(f"model.order_head must be one of {self.ORDER_HEADS}, got {order_head!r}")
        if embedder not in EMBEDDERS:
            raise ValueError(f"model.embedder must be one of {tuple(EMBEDDERS)}, got {embedder!r}")
        self.order_head_kind = order_head
        self.embedder = EMBEDDERS[embedder](image_size, embed_dim)
        inputs = 2 * embed_dim if order_head == "concat" else embed_dim
        self.order_head = nn.Sequential(nn.Linear(inputs, hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, 1))

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., 3, H, W)`` float frames -> ``(..., D)`` embeddings."""
        lead = x.shape[:-3]
        return self.embedder(x.reshape(-1, *x.shape[-3:])).reshape(*lead, -1)

    def order_logit(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """Embeddings ``(..., D)`` of two frames -> ``(...)`` logit of "first comes before second"."""
        if self.order_head_kind == "difference":
            return (self.order_head(second) - self.order_head(first)).squeeze(-1)
        return self.order_head(torch.cat([first, second], dim=-1)).squeeze(-1)

    def forward(self, frames_a: torch.Tensor, frames_b: torch.Tensor) -> torch.Tensor:
        """Float frames ``(N, 3, H, W)`` each -> ``(N,)`` logits. Both go through the embedder in one
        batch so BatchNorm sees the statistics of all frames of the step."""
        embeddings = self.embed(torch.cat([frames_a, frames_b], dim=0))
        first, second = embeddings.chunk(2, dim=0)
        return self.order_logit(first, second)

    @property
    def members(self) -> list["TimeOrderNet"]:
        return [self]

    def inference_embedder(self) -> nn.Module:
        return InferenceEmbedder(self.embedder)


class TimeOrderEnsemble(nn.Module):
    """Several independently initialised g's of one subtask (beyond the paper), with g's interface:
    an embedding is the members' embeddings side by side, the logit is the mean of the members'
    logits. Each member is trained on its own loss (the reward module averages them); PPO then climbs
    the mean, where one member's spurious maxima off the demos are outvoted."""

    def __init__(self, members: list[TimeOrderNet]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        self.nets = nn.ModuleList(members)
        self.embed_dim = members[0].embedder.embed_dim

    @property
    def members(self) -> list[TimeOrderNet]:
        return list(self.nets)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([net.embed(x) for net in self.nets], dim=-1)

    def order_logit(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        parts = zip(first.split(self.embed_dim, dim=-1), second.split(self.embed_dim, dim=-1))
        return torch.stack([net.order_logit(a, b) for net, (a, b) in zip(self.nets, parts)]).mean(0)

    def forward(self, frames_a: torch.Tensor, frames_b: torch.Tensor) -> torch.Tensor:
        return torch.stack([net(frames_a, frames_b) for net in self.nets]).mean(0)

    def inference_embedder(self) -> nn.Module:
        return _ConcatEmbedders([net.inference_embedder() for net in self.nets])


class _ConcatEmbedders(nn.Module):
    def __init__(self, embedders: list[nn.Module]):
        super().__init__()
        self.embedders = nn.ModuleList(embedders)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([embedder(x) for embedder in self.embedders], dim=-1)


class LearnedReward(nn.Module):
    """The reward of one subtask's g, batched, in inference mode. Two forms:

    - ``progress`` (the paper): R_t = g(o_0, o_{t+1}) - g(o_0, o_t), o_0 the episode's first frame;
    - ``potential`` (beyond the paper; needs g's ``difference`` head): R_t = h(o_{t+1}) - h(goal),
      with ``goal_frame`` the demo's last frame of the subtask. A state reward rather than a
      difference of states: per step it says how far from the demo's end the state looks, where
      the progress form says how much one step changed that, which for a step under a pixel is
      mostly noise (docs/results.md). It is <= 0 near the demo's end, so, as with the env's own
      reward, finishing the subtask (which ends the episode) is never worse than lingering.

    Use: whole sequences ``reward(frames)`` with ``frames (B, T, H, W, 3)`` -> ``(B, T-1)`` rewards,
    ``cumulative_reward(frames)`` -> ``(B, T)``; step by step (the RL wrappers) ``embed_frames``
    once per frame and ``step_rewards(anchor, before, after)`` on embeddings.

    ``scale`` multiplies every reward (a tunable the paper left at 1). The reward is a frozen copy:
    frames are embedded by ``net``'s inference copy of its embedder, made when the reward is built
    (an :class:`InferenceEmbedder` per member: BatchNorm folded into the convs).
    """

    FORMS = ("progress", "potential")

    def __init__(self, net: TimeOrderNet | TimeOrderEnsemble, scale: float = 1.0, form: str = "progress",
                 goal_frame: np.ndarray | torch.Tensor | None = None):
        super().__init__()
        if form not in self.FORMS:
            raise ValueError(f"reward form must be one of {self.FORMS}, got {form!r}")
        self.net = net
        self.scale = float(scale)
        self.form = form
        self.requires_grad_(False)
        self.train(False)
        self.embedder = net.inference_embedder()
        self.register_buffer("goal_embedding", None, persistent=False)
        if form == "potential":
            if any(member.order_head_kind != "difference" for member in net.members):
                raise ValueError("the potential reward needs g's per-frame score: train it with model.order_head=difference")
            if goal_frame is None:
                raise ValueError("the potential reward needs the demo's goal frame of the subtask")
            self.register_buffer("goal_embedding", self.embed_frames(torch.as_tensor(goal_frame)[None]), persistent=False)

    def train(self, mode: bool = True) -> "LearnedReward":
        # always inference: BatchNorm must use its running statistics, whatever the batch size
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    @torch.no_grad()
    def embed_frames(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = frames_to_input(frames, self.device)
        return self.embedder(x.reshape(-1, *x.shape[-3:])).reshape(*x.shape[:-3], -1)

    @torch.no_grad()
    def step_rewards(self, anchor: torch.Tensor, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        """Embeddings ``(..., D)`` of o_0, o_t and o_{t+1} -> rewards R_t ``(...)``."""
        logit = self.net.order_logit
        if self.form == "potential":
            return self.scale * logit(self.goal_embedding.expand_as(after), after)
        return self.scale * (logit(anchor, after) - logit(anchor, before))

    @torch.no_grad()
    def cumulative_reward(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``(B, T, ...)`` frames -> ``(B, T)``: the sum of R_0..R_{t-1} (progress form: g(o_0, o_t) - g(o_0, o_0))."""
        embeddings = self.embed_frames(frames)
        anchors = embeddings[:, :1].expand_as(embeddings)
        if self.form == "potential":
            rewards = self.step_rewards(anchors[:, 1:], embeddings[:, :-1], embeddings[:, 1:])
            return torch.cat([torch.zeros_like(rewards[:, :1]), rewards.cumsum(dim=1)], dim=1)
        g = self.scale * self.net.order_logit(anchors, embeddings)
        return g - g[:, :1]

    @torch.no_grad()
    def forward(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``(B, T, ...)`` frames -> ``(B, T-1)`` rewards R_0..R_{T-2}."""
        return self.cumulative_reward(frames).diff(dim=1)
