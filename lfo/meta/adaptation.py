"""Inner loops of MAML (learn2learn) and Reptile, generic over any `net(x) -> (N, K)` of ONE video.

MAML: `learn2learn.algorithms.MAML` wraps the network; `maml_adapt` clones it and takes
`steps` full-batch SGD steps (learning rate `MAML.lr`) on the demo (support) snippets. With
`first_order=False` the clone stays differentiable through the inner steps, so the query loss of
the clone back-propagates second-order gradients into the meta-parameters.

Reptile (learn2learn has no class for it): `reptile_adapt` clones the network with
`learn2learn.clone_module`, detaches the clone (its parameters become independent leaves) and
trains it with a plain torch optimizer (SGD or Adam) for `steps` full-batch steps on a list of
videos: during meta-training the whole episode (support and query, each video its own forward,
as Reptile trains on all of a task's data), at evaluation the support only. `reptile_meta_loss`
then turns the adapted clones into a surrogate loss whose gradient with respect to the
meta-parameters is theta - mean_i(theta_adapted_i): any outer optimizer applies it, under
Lightning's automatic optimization (the loss is returned from `training_step`) or manual
optimization (call `manual_backward` on it) alike.

Labels -1 (none of the above) and masked (padding) entries are ignored by every loss here.
"""

from __future__ import annotations

import learn2learn as l2l
import torch
import torch.nn.functional as F
from torch import nn

REPTILE_INNER_OPTIMIZERS = ("sgd", "adam")


def masked_cross_entropy(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean softmax cross-entropy over the snippets that are real (`mask`) and labelled (>= 0).

    With no such snippet the result is a zero that still depends on `logits`, so `autograd.grad`
    and `backward` keep working (with zero gradients) instead of failing.
    """
    keep = labels >= 0
    if mask is not None:
        keep = keep & mask
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], labels[keep])


def maml_adapt(
    maml: l2l.algorithms.MAML,
    x: torch.Tensor,
    y: torch.Tensor,
    mask: torch.Tensor | None,
    steps: int,
    first_order: bool | None = None,
) -> tuple[l2l.algorithms.MAML, torch.Tensor | None]:
    """A clone of `maml` adapted by `steps` SGD steps on one video; also the loss before adapting.

    `first_order=None` uses the wrapper's own setting. At evaluation pass `first_order=True`: the
    adapted weights are the same, only no graph of the inner steps is kept.
    """
    loss_before = None
    with torch.enable_grad():  # evaluation loops run under no_grad; cloning and adapting need autograd
        learner = maml.clone(first_order=first_order)
        for _ in range(steps):
            loss = masked_cross_entropy(learner(x), y, mask)
            if loss_before is None:
                loss_before = loss.detach()
            learner.adapt(loss, first_order=first_order)
    return learner, loss_before


def reptile_adapt(
    net: nn.Module,
    videos: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]],
    steps: int,
    lr: float,
    optimizer: str = "sgd",
) -> tuple[nn.Module, torch.Tensor | None]:
    """An independent copy of `net` trained for `steps` full-batch steps on `videos`.

    `videos` is a list of `(x, y, mask)`, one per video; each step sums the masked cross-entropy
    of every video weighted by its number of labelled snippets (one mean over the episode). Also
    returns the loss before the first step. `net` itself is left untouched.
    """
    if optimizer not in REPTILE_INNER_OPTIMIZERS:
        raise ValueError(f"reptile inner optimizer must be one of {REPTILE_INNER_OPTIMIZERS}, got {optimizer!r}")
    loss_before = None
    with torch.enable_grad():  # evaluation loops run under no_grad; cloning and adapting need autograd
        adapted = l2l.clone_module(net)
        l2l.detach_module(adapted, keep_requires_grad=True)
        for module in adapted.modules():
            if isinstance(module, nn.RNNBase):
                module.flatten_parameters()  # cuDNN wants one weight buffer (a no-op on the CPU)
        params = [p for p in adapted.parameters() if p.requires_grad]
        inner_opt = torch.optim.SGD(params, lr=lr) if optimizer == "sgd" else torch.optim.Adam(params, lr=lr)
        for _ in range(steps):
            loss = _episode_loss(adapted, videos)
            if loss_before is None:
                loss_before = loss.detach()
            inner_opt.zero_grad(set_to_none=True)
            loss.backward()
            inner_opt.step()
    return adapted, loss_before


def _episode_loss(net: nn.Module, videos) -> torch.Tensor:
    total, count = 0.0, 0
    for x, y, mask in videos:
        n_labelled = int(((y >= 0) & mask).sum()) if mask is not None else int((y >= 0).sum())
        total = total + masked_cross_entropy(net(x), y, mask) * n_labelled
        count += n_labelled
    return total / max(count, 1)


def reptile_meta_loss(net: nn.Module, adapted_nets: list[nn.Module]) -> torch.Tensor:
    """Surrogate loss with d/d theta = theta - mean_i(theta_adapted_i) (the Reptile direction).

    0.5 * ||theta - mean_i theta_i||^2, with the adapted weights treated as constants. Its value is
    the squared length of the meta-step, a useful thing to log.
    """
    if not adapted_nets:
        raise ValueError("reptile_meta_loss needs at least one adapted network")
    meta_params = [p for p in net.parameters() if p.requires_grad]
    per_net = [[p for p in a.parameters() if p.requires_grad] for a in adapted_nets]
    loss = 0.0
    for i, theta in enumerate(meta_params):
        target = torch.stack([params[i].detach() for params in per_net]).mean(0)
        loss = loss + 0.5 * (theta - target).pow(2).sum()
    return loss
