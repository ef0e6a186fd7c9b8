"""Train one lfo model: ``python train.py model=<model> data=<data> [overrides]``.

See configs/train.yaml for the groups and lfo/training.py for the run itself.
"""

import sys

import hydra
from omegaconf import DictConfig

from lfo.errors import LfoInputError


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from lfo.suites import run_suite
    from lfo.training import train

    try:
        if cfg.get("suite"):
            # an experiment of several runs (the paper's tables, the demo): see lfo/suites.py
            run_suite(cfg)
            return None
        metrics = train(cfg)
    except LfoInputError as err:
        sys.exit(f"error: {err}")
    # for Hydra sweepers: the value to optimise, when the config names one
    return metrics.get(cfg.get("optimized_metric")) if cfg.get("optimized_metric") else None


if __name__ == "__main__":
    # imported here and in main(), not above: a spawned process (an embedding worker) re-imports this
    # module as __mp_main__, and would load Lightning for nothing. Before main(): Lightning sets up its
    # loggers on import, and after Hydra's set-up it would print each line twice
    import lfo.suites  # noqa: F401
    main()
