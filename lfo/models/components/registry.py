"""Networks by name, built from primitive dicts so that module hyper-parameters stay primitive
(checkpoints then load with ``weights_only=True``)."""

from __future__ import annotations

from typing import Any, Callable, Mapping

from torch import nn

from lfo.models.components.cnn3d import Cnn3d
from lfo.models.components.gru import GRUNet

# name -> factory taking the spec's other keys as keyword arguments
NETS: dict[str, Callable[..., nn.Module]] = {
    "cnn3d": Cnn3d,
    "gru": GRUNet,
}


def build_net(spec: Mapping[str, Any]) -> nn.Module:
    """``{"name": "cnn3d", "n_way": 2}`` -> ``Cnn3d(n_way=2)``."""
    spec = dict(spec)
    name = spec.pop("name", None)
    if name not in NETS:
        raise ValueError(f"model.net.name: expected one of {sorted(NETS)}, got {name!r}")
    try:
        return NETS[name](**spec)
    except TypeError as error:  # an unknown or missing key of the spec
        raise ValueError(f"model.net: bad keys for {name!r} ({error})") from error


def with_n_way_from(spec: Mapping[str, Any], datamodule, attribute: str) -> dict:
    """``spec`` with a null ``n_way`` filled from ``datamodule.<attribute>`` (known after its
    setup), so a head can be sized by the data. Raises when neither says how many classes."""
    spec = dict(spec)
    if spec.get("n_way") is None:
        n_way = getattr(datamodule, attribute, None) if datamodule is not None else None
        if n_way is None:
            raise ValueError(f"model.net.n_way is null and the datamodule has no {attribute}: set model.net.n_way")
        spec["n_way"] = int(n_way)
    return spec
