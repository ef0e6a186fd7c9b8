"""Meta-learning inner loops: MAML (learn2learn) and Reptile, generic over the network."""

from lfo.meta.adaptation import (
    REPTILE_INNER_OPTIMIZERS,
    maml_adapt,
    masked_cross_entropy,
    reptile_adapt,
    reptile_meta_loss,
)

__all__ = [
    "REPTILE_INNER_OPTIMIZERS",
    "maml_adapt",
    "masked_cross_entropy",
    "reptile_adapt",
    "reptile_meta_loss",
]
