"""The recurrent network of the ActivityNet experiment (REFERENCE §3, the paper's "RNN").

Two fully connected layers on each snippet feature (500-d C3D vectors), a GRU over the
snippets of one video in time order, and a dense classification head: ``net(x)`` maps the
``(N, 500)`` features of ONE video to ``(N, K)`` logits; ``net.features(x)`` gives the GRU's
``(N, hidden_dim)`` outputs (the baseline's embedding for nearest-demo-snippet labelling).

Second-order gradients (MAML with ``first_order=False``) through cuDNN's GRU kernels are not
supported by PyTorch (the cuDNN RNN backward is not differentiable). ``use_cudnn=False`` runs the
GRU with the native kernels instead, which are twice differentiable on every device; the
``maml_gru`` config keeps cuDNN and uses first-order MAML by default.
"""

from __future__ import annotations

import torch
from torch import nn


class GRUBackbone(nn.Module):
    """FC-ReLU-FC-ReLU on each snippet, then a (uni- or bi-directional) GRU over the sequence."""

    def __init__(
        self,
        input_dim: int = 500,
        fc_dim: int = 256,
        hidden_dim: int = 256,
        num_layers: int = 1,
        bidirectional: bool = False,
        dropout: float = 0.0,
        use_cudnn: bool = True,
    ):
        super().__init__()
        self.input_dim = input_dim
        self.use_cudnn = use_cudnn
        self.snippet_fc = nn.Sequential(
            nn.Linear(input_dim, fc_dim),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(fc_dim, fc_dim),
            nn.ReLU(),
        )
        self.gru = nn.GRU(fc_dim, hidden_dim, num_layers=num_layers, batch_first=True, bidirectional=bidirectional)
        self.out_dim = hidden_dim * (2 if bidirectional else 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, input_dim)`` snippets of one video -> ``(N, out_dim)``; a leading batch dimension
        ``(B, N, input_dim)`` (equal-length videos) is accepted too."""
        if x.shape[-1] != self.input_dim or x.dim() not in (2, 3):
            raise ValueError(
                f"GRU net: expected (N, {self.input_dim}) or (B, N, {self.input_dim}), got {tuple(x.shape)}"
            )
        one_video = x.dim() == 2
        h = self.snippet_fc(x.unsqueeze(0) if one_video else x)
        with torch.backends.cudnn.flags(enabled=self.use_cudnn and torch.backends.cudnn.enabled):
            h, _ = self.gru(h)
        return h.squeeze(0) if one_video else h


class GRUNet(nn.Module):
    """``backbone`` (per-snippet FCs + GRU) and ``head`` (``nn.Linear`` -> ``n_way`` logits)."""

    def __init__(
        self,
        input_dim: int = 500,
        n_way: int = 5,
        fc_dim: int = 256,
        hidden_dim: int = 256,
        num_layers: int = 1,
        bidirectional: bool = False,
        dropout: float = 0.0,
        use_cudnn: bool = True,
    ):
        super().__init__()
        self.backbone = GRUBackbone(input_dim, fc_dim, hidden_dim, num_layers, bidirectional, dropout, use_cudnn)
        self.head = nn.Linear(self.backbone.out_dim, n_way)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x))
