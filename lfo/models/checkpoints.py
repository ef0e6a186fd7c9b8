"""Fine-tuning from a checkpoint: weights only (no optimizer or loop state), head excluded.

``model.init_from=<checkpoint>`` (fine-tune) is not ``ckpt_path=`` (resume the full training
state). The checkpoint may be a Lightning checkpoint of any localizer (its net stored under some
attribute prefix, e.g. ``net.``) or a plain ``state_dict`` of the net itself.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import NamedTuple, Sequence

import torch
from torch import nn

from lfo.errors import LfoInputError
from lfo.runs import read_checkpoint

log = logging.getLogger(__name__)

# where a checkpoint keeps the model.init_from path its weights started from (for the record)
INITIALIZED_FROM_KEY = "lfo_initialized_from"


class LoadReport(NamedTuple):
    loaded: list[str]
    missing: list[str]  # keys of the net left at their fresh values (the head among them)
    unexpected: list[str]  # keys of the checkpoint's net that the net does not have


def _net_state_dict(checkpoint: dict, path: Path) -> dict[str, torch.Tensor]:
    """The net's own keys: the Lightning ``state_dict`` with the prefix before ``backbone.`` removed."""
    state = checkpoint.get("state_dict", checkpoint)
    if not isinstance(state, dict):
        raise LfoInputError(f"model.init_from={path}: expected a Lightning checkpoint or a state_dict, got {type(state).__name__}")
    backbone_keys = [k for k in state if k.startswith("backbone.") or ".backbone." in k]
    if not backbone_keys:
        raise LfoInputError(f"model.init_from={path}: no 'backbone.' weights in the checkpoint (first keys: {list(state)[:5]})")
    prefix = backbone_keys[0][: backbone_keys[0].index("backbone.")]  # e.g. "net." or ""
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def forget_init_from(checkpoint: dict) -> None:
    """For ``on_save_checkpoint``: the weights are in this checkpoint, so loading it must not read
    the ``model.init_from`` file again (it may be gone); the path is kept under
    :data:`INITIALIZED_FROM_KEY`."""
    hparams = checkpoint.get("hyper_parameters")
    if hparams is not None and hparams.get("init_from"):
        checkpoint[INITIALIZED_FROM_KEY] = hparams["init_from"]
        hparams["init_from"] = None


def init_from_checkpoint(net: nn.Module, path: str | Path, exclude: Sequence[str] = ("head.",)) -> LoadReport:
    """Copy the weights of ``path`` into ``net``, except keys starting with ``exclude`` (the head,
    whose size depends on the task). Reports (and logs) the loaded, missing and unexpected keys."""
    path = Path(path)
    checkpoint = read_checkpoint(path, "model.init_from")
    source = {k: v for k, v in _net_state_dict(checkpoint, path).items() if not k.startswith(tuple(exclude))}
    target = net.state_dict()
    spec = (checkpoint.get("hyper_parameters") or {}).get("net")
    was = f"; the checkpoint's model.net was {spec}" if spec else ""
    mismatched = [k for k, v in source.items() if k in target and target[k].shape != v.shape]
    if mismatched:
        shapes = {k: (tuple(source[k].shape), tuple(target[k].shape)) for k in mismatched}
        hint = f"{was}: match its sizes (e.g. model.net.channels)" if spec else ""
        raise LfoInputError(f"model.init_from={path}: weights of another shape than the net's (checkpoint, net): "
                            f"{shapes}{hint}")
    result = net.load_state_dict(source, strict=False)
    report = LoadReport(sorted(set(source) & set(target)), sorted(result.missing_keys), sorted(result.unexpected_keys))
    # another architecture: loading what little matches would fine-tune from scratch unnoticed
    # (learned weights only: running statistics of another normalisation may start fresh)
    learned = {name for name, _ in net.named_parameters()}
    missing_backbone = [k for k in report.missing if k.startswith("backbone.") and k in learned]
    if missing_backbone:
        raise LfoInputError(
            f"model.init_from={path}: {len(missing_backbone)} of the net's backbone weights are not in it "
            f"(first: {missing_backbone[:3]}){was}"
        )
    log.info(
        "init_from %s: loaded %d tensors; missing (left fresh): %s; unexpected (ignored): %s",
        path, len(report.loaded), report.missing or "none", report.unexpected or "none",
    )
    return report


class NetFromSpec:
    """For LightningModules whose ``hparams.net`` is a primitive net spec: builds ``self.net``
    (then ``init_from`` weights, head excluded), at construction when ``n_way`` is given, else at
    ``setup`` from the datamodule attribute named by ``n_way_attribute``."""

    n_way_attribute: str = "n_way"

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        forget_init_from(checkpoint)

    def _build_net(self, spec: dict) -> None:
        from lfo.models.components.registry import build_net

        self.net = build_net(spec)
        if self.hparams.init_from:
            # weights only, head excluded: the shared loader reports missing/unexpected keys
            init_from_checkpoint(self.net, self.hparams.init_from)

    def setup(self, stage: str) -> None:
        if self.net is not None:
            return
        from lfo.models.components.registry import with_n_way_from

        # stored in hparams so that load_from_checkpoint rebuilds the same head
        self.hparams.net = with_n_way_from(self.hparams.net, self.trainer.datamodule, self.n_way_attribute)
        self._build_net(self.hparams.net)
