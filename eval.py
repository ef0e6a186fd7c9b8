"""Evaluate a trained checkpoint: ``python eval.py ckpt_path=<checkpoint> data=<data>``.

The module class is read from the checkpoint; the DataModule's test sets carry the evaluation
protocol (held-out pairs, at most 100 per task, 3 repeats, mean and std).
"""

import sys

import hydra
from omegaconf import DictConfig

from lfo.errors import LfoInputError
from lfo.training import evaluate


@hydra.main(version_base="1.3", config_path="configs", config_name="eval")
def main(cfg: DictConfig) -> None:
    try:
        evaluate(cfg)
    except LfoInputError as err:
        sys.exit(f"error: {err}")


if __name__ == "__main__":
    main()
