"""What every run does around training: build config lists, save the resolved config, write
``metrics.json`` atomically, load a trained module back from its checkpoint, and name the
trainer's evaluation loaders."""

from __future__ import annotations

import csv
import importlib
import inspect
import json
import logging
import math
import os
import pickle
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.errors import InstantiationException
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from lfo.errors import LfoInputError

log = logging.getLogger(__name__)

MODULE_CLASS_KEY = "lfo_module_class"
DATAMODULE_CLASS_KEY = "lfo_datamodule_class"


def instantiate(node: DictConfig, **kwargs):
    """``hydra.utils.instantiate``, with bad input raised as itself: Hydra wraps what a constructor
    raises, and the entry points print only an :class:`LfoInputError` as a plain message."""
    try:
        return hydra.utils.instantiate(node, **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, LfoInputError):
            raise err.__cause__ from None
        raise


def instantiate_group(cfg: DictConfig | None) -> list[Any]:
    """Instantiate every entry with a ``_target_`` of a config group such as ``callbacks`` or ``logger``."""
    if not cfg:
        return []
    if not isinstance(cfg, DictConfig):
        raise TypeError(f"expected a mapping of configs, got {type(cfg).__name__}")
    return [instantiate(c) for c in cfg.values() if isinstance(c, DictConfig) and "_target_" in c]


@contextmanager
def atomic_file(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary file beside ``path`` to write in the block, renamed to ``path`` when it ends:
    readers never see half a file, and a failure leaves nothing behind. The file gets the mode a
    plain ``open`` would give it (0o666 less the umask), not ``mkstemp``'s owner-only 0o600, so a
    run's results stay readable to whoever may read its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_file`."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def save_resolved_config(cfg: DictConfig, output_dir: str | Path) -> Path:
    path = Path(output_dir) / "config.yaml"
    atomic_write_text(path, OmegaConf.to_yaml(cfg, resolve=True))
    return path


def scalar_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """Flat ``{name: float}`` of the scalar entries (tensors included), non-finite kept as null-able floats."""
    flat = {}
    for key, value in metrics.items():
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            value = value.item()
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            flat[key] = float(value)
    return flat


def write_metrics(metrics: dict[str, Any], output_dir: str | Path) -> Path:
    flat = {k: (v if math.isfinite(v) else None) for k, v in sorted(scalar_metrics(metrics).items())}
    path = Path(output_dir) / "metrics.json"
    atomic_write_text(path, json.dumps(flat, indent=2) + "\n")
    return path


def read_checkpoint(path: str | Path, setting: str, **load_kwargs) -> dict:
    """``torch.load`` of the file a setting (``ckpt_path``, ``model.init_from``) names, on the CPU and
    ``weights_only``; a missing or unreadable file is an :class:`LfoInputError` naming both."""
    path = Path(path)
    if not path.is_file():
        raise LfoInputError(f"{setting}={path}: no such checkpoint file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True, **load_kwargs)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError) as err:
        raise LfoInputError(f"{setting}={path}: not a readable PyTorch checkpoint (truncated, or another "
                            f"format?): {err}") from err
    if not isinstance(checkpoint, dict):
        raise LfoInputError(f"{setting}={path}: expected a checkpoint (a dict), got {type(checkpoint).__name__}")
    return checkpoint


def checkpoint_step(path: str | Path) -> int | None:
    """The ``global_step`` a checkpoint file was saved at; None when ``path`` is no file (Lightning's
    ``ckpt_path="last"`` and the like)."""
    if not Path(path).is_file():
        return None
    checkpoint = read_checkpoint(path, "ckpt_path", mmap=True)
    if "global_step" not in checkpoint:
        raise LfoInputError(f"ckpt_path={path}: no 'global_step', so not a Lightning training checkpoint to resume "
                            f"(to start from its weights only, use model.init_from=)")
    return int(checkpoint["global_step"])


@rank_zero_only  # other ranks log nothing (their experiment is a dummy)
def keep_csv_history(loggers, resume_step: int | None = None) -> None:
    """A resumed run (``ckpt_path=``) keeps the rows its CSV logs already hold, up to its checkpoint.

    Lightning's CSVLogger deletes an existing ``metrics.csv`` when its writer starts; this starts
    the writer, puts the old rows back and makes the writer know their columns, so that its later
    saves append to them (or rewrite them under a wider header). Rows at ``resume_step`` or later
    were logged after the checkpoint by the process that stopped, and the resumed run logs those
    steps again: they are dropped, so that each step is in the file once."""
    for logger in loggers:
        if not isinstance(logger, L.pytorch.loggers.CSVLogger):
            continue
        path = Path(logger.log_dir) / "metrics.csv"
        if not path.is_file():
            continue
        # kept as bytes, line by line, so that the csv module's line endings stay as they were;
        # one row per line (metrics hold no newlines)
        lines = path.read_bytes().splitlines(keepends=True)
        rows = list(csv.reader(line.decode() for line in lines))
        header = rows[0] if rows else []
        if resume_step is not None and "step" in header:
            column = header.index("step")
            steps = [row[column] if column < len(row) else "" for row in rows[1:]]
            kept = [line for line, step in zip(lines[1:], steps) if not step or int(float(step)) < resume_step]
            lines = lines[:1] + kept
        writer = logger.experiment  # deletes the file
        path.write_bytes(b"".join(lines))
        writer.metrics_keys = sorted(set(writer.metrics_keys) | set(header))


def best_checkpoint(trainer: L.Trainer) -> str | None:
    """The fit's best checkpoint on its monitored key; None (the final weights) when nothing is monitored.

    Without a monitor ModelCheckpoint's "best" is merely its last save at a validation, which can be
    steps older than the end of the fit.
    """
    checkpoint = trainer.checkpoint_callback
    if checkpoint is None or checkpoint.monitor is None or not checkpoint.best_model_path:
        return None
    return checkpoint.best_model_path


def keep_best_checkpoint(trainer: L.Trainer, path: Path, final: Path) -> None:
    """Copy the fit's :func:`best_checkpoint` to ``path``, atomically (rank zero); without a
    monitored best, the final weights' checkpoint ``final``."""
    path = Path(path)
    source = best_checkpoint(trainer) or str(final)
    if trainer.is_global_zero:
        with atomic_file(path) as temporary:
            shutil.copyfile(source, temporary)
    trainer.strategy.barrier()


class RecordModuleClass(L.Callback):
    """Stores the LightningModule's import path in each checkpoint, so ``eval.py`` and the reward
    pipeline can rebuild the right module (and refuse a checkpoint of the wrong kind), and the
    DataModule's, so ``eval.py`` can refuse data of another kind (:func:`check_evaluation_data`) and
    ``model.init_from`` compare splits only on data of its kind (:func:`warn_if_init_data_differ`)."""

    def on_save_checkpoint(self, trainer, pl_module, checkpoint):
        checkpoint[MODULE_CLASS_KEY] = _class_path(pl_module)
        if trainer.datamodule is not None:  # and its data's, which eval.py checks against
            checkpoint[DATAMODULE_CLASS_KEY] = _class_path(trainer.datamodule)


def _class_path(obj) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def _data_kind_difference(checkpoint: dict, datamodule: L.LightningDataModule) -> str | None:
    """How the kind of data a checkpoint (loaded dict) was trained on differs from ``datamodule``'s, if it does."""
    trained_class, trained = checkpoint.get(DATAMODULE_CLASS_KEY), checkpoint.get("datamodule_hyper_parameters")
    name = type(datamodule).__name__
    if trained_class and trained_class != _class_path(datamodule):
        return f"trained on {trained_class.rpartition('.')[2]} data, {name} here"
    foreign = sorted(set(trained or {}) - set(inspect.signature(type(datamodule).__init__).parameters))
    if not trained_class and foreign:  # written before the class was recorded: tell the kind by the settings
        return f"trained on other data than {name} (settings it does not have: {foreign[:5]})"
    return None


def split_differences(checkpoint: dict, datamodule: L.LightningDataModule) -> list[str]:
    """Where the data a checkpoint (loaded dict) was trained on, of ``datamodule``'s kind, differ from
    ``datamodule``'s in what decides the held-out and validation videos and the net's input
    (:meth:`split_signature`); a checkpoint without data settings has none to compare. Its signature is
    rebuilt from its ``split_settings`` alone, so that its other (training-only) settings are not
    validated again; paths and test budgets may differ."""
    trained = checkpoint.get("datamodule_hyper_parameters")
    if not trained or not hasattr(datamodule, "split_signature"):
        return []
    try:
        trained_data = type(datamodule)(**{k: trained[k] for k in datamodule.split_settings if k in trained})
    except (TypeError, ValueError) as err:
        return [f"its data settings do not make a {type(datamodule).__name__} ({err})"]
    as_trained, here = trained_data.split_signature(), datamodule.split_signature()
    differ = []
    for key, was in as_trained.items():
        now = here.get(key)
        if was == now:
            continue
        if isinstance(was, dict) and isinstance(now, dict):
            keys = sorted(k for k in set(was) | set(now) if was.get(k) != now.get(k))
            was, now = {k: was.get(k) for k in keys}, {k: now.get(k) for k in keys}
        differ.append(f"{key}: {was!r} in training, {now!r} here")
    return differ


def check_evaluation_data(ckpt_path: str | Path, datamodule: L.LightningDataModule) -> None:
    """``eval.py`` on the data the checkpoint was trained on: the same kind, and no
    :func:`split_differences`, or the test sets could hold videos it trained on, or other tasks."""
    checkpoint = read_checkpoint(ckpt_path, "ckpt_path", mmap=True)
    kind = _data_kind_difference(checkpoint, datamodule)
    if kind:
        raise LfoInputError(f"ckpt_path={ckpt_path}: {kind}: evaluate it with the data config it was trained with (data=...)")
    differ = split_differences(checkpoint, datamodule)
    if differ:
        raise LfoInputError(
            f"ckpt_path={ckpt_path}: the evaluation data differ from its training run's in what decides the held-out "
            f"or validation videos or the net's input: {'; '.join(differ)}. Pass the training values (data.split_seed="
            f"null follows seed=)"
        )


def warn_if_init_data_differ(init_from: str | Path, datamodule: L.LightningDataModule) -> list[str]:
    """``model.init_from`` on data of the checkpoint's kind, split otherwise than its training run: this run's
    held-out videos may be among those the weights trained on (a MAML seed from another seed's classifier),
    so its same-task test would not be held out. Said, not refused: starting from weights of other data
    is allowed (and data of another kind shares no videos). Returns the differences."""
    checkpoint = read_checkpoint(init_from, "model.init_from")
    if _data_kind_difference(checkpoint, datamodule):
        return []
    differ = split_differences(checkpoint, datamodule)
    if differ:
        log.warning("model.init_from=%s: this run's data differ from that checkpoint's training data in what decides "
                    "the held-out and validation videos or the net's input: %s. Its weights may have trained on this "
                    "run's test or validation videos; to keep its split, pass the values it trained with",
                    init_from, "; ".join(differ))
    return differ


def checkpoint_module_class(ckpt_path: str | Path, setting: str = "ckpt_path") -> type[L.LightningModule]:
    """The module class a checkpoint records; ``setting`` names where the path came from, for errors."""
    path = Path(ckpt_path)
    checkpoint = read_checkpoint(path, setting, mmap=True)  # one key: the weights stay on disk
    if MODULE_CLASS_KEY not in checkpoint:
        raise LfoInputError(
            f"{setting}={path}: no '{MODULE_CLASS_KEY}' entry; expected a checkpoint written by lfo's train.py"
        )
    module_path, _, name = checkpoint[MODULE_CLASS_KEY].rpartition(".")
    return getattr(importlib.import_module(module_path), name)


def load_module(ckpt_path: str | Path, expected: type | tuple[type, ...] | None = None, setting: str = "ckpt_path",
                **overrides):
    """Rebuild the module a checkpoint was trained as (weights_only loading); ``setting`` names
    where the path came from, for errors. Its weights are the checkpoint's own: a fine-tuned
    module does not read its ``init_from`` file again (checkpoints written before
    ``forget_init_from`` still name one)."""
    cls = checkpoint_module_class(ckpt_path, setting)
    if expected is not None and not issubclass(cls, expected):
        names = expected.__name__ if isinstance(expected, type) else " or ".join(e.__name__ for e in expected)
        raise LfoInputError(f"{setting}={ckpt_path}: a {cls.__name__} checkpoint, expected {names}")
    # Lightning drops keywords the module does not take: a misspelt override would go unnoticed
    parameters = inspect.signature(cls.__init__).parameters
    settings = [name for name in parameters if name != "self"]
    unknown = sorted(set(overrides) - set(settings))
    if unknown and not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        raise LfoInputError(f"model_overrides.{unknown[0]}: {cls.__name__} ({ckpt_path}) has no such setting; "
                            f"its settings: {settings}")
    if "init_from" in settings:
        overrides.setdefault("init_from", None)
    try:
        return cls.load_from_checkpoint(ckpt_path, map_location="cpu", weights_only=True, **overrides)
    except LfoInputError as error:  # a setting of the checkpoint's (or an override) the module refuses: say whose
        named = str(error)
        raise LfoInputError(named if named.startswith(f"{setting}=") else f"{setting}={ckpt_path}: {named}") from None


def from_every_process(trainer, value) -> list:
    """``[value]`` of each process under DDP (``all_gather_object``), so that every rank computes the
    same protocol numbers from all the pairs; ``[value]`` in one process."""
    if trainer.world_size <= 1 or not torch.distributed.is_initialized():
        return [value]
    gathered = [None] * trainer.world_size
    torch.distributed.all_gather_object(gathered, value)
    return gathered


def loader_name(trainer, dataloader_idx: int, names_attribute: str, default: str = "") -> str:
    """The name of one of the trainer's evaluation loaders, from the datamodule's list
    (``test_set_names``, ``val_set_names``); without one: ``default`` for the first loader,
    ``<default>_<index>`` (or the index) for the others."""
    datamodule = trainer.datamodule
    names = getattr(datamodule, names_attribute, None) if datamodule is not None else None
    if names and dataloader_idx < len(names):
        return names[dataloader_idx]
    if dataloader_idx == 0:
        return default
    return f"{default}_{dataloader_idx}" if default else str(dataloader_idx)
